"""The orchestrator's Prometheus metrics (``docs/architecture.md``, "Metrics"): one registry, names and base
units as documented.

Every series carries a ``robot`` label (one orchestrator may drive several robots), except
``trisystem_tls_refused_total{link,reason}``: a refused peer is no robot yet. ``/metrics`` of the orchestrator's
HTTP server exposes ``REGISTRY`` (see ``orchestrator.http``).
"""

from __future__ import annotations

from prometheus_client import (
    PLATFORM_COLLECTOR,
    PROCESS_COLLECTOR,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

from trisystem.memory import HeapCollector

REGISTRY = CollectorRegistry(auto_describe=True)
REGISTRY.register(PROCESS_COLLECTOR)
REGISTRY.register(PLATFORM_COLLECTOR)
HeapCollector(REGISTRY)

# From 1 ms (a critic call on loopback) to 30 s (a real-weights VLM on CPU).
RPC_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
# Around the 50 ms control period of a 20 Hz robot.
PERIOD_BUCKETS = (0.04, 0.045, 0.048, 0.049, 0.0495, 0.05, 0.0505, 0.051, 0.052, 0.055, 0.06, 0.075, 0.1, 0.2)

BRAIN_CALLS = Counter("trisystem_brain_calls", "Brain (System Two) queries, by why they were made",
                      ["robot", "reason"], registry=REGISTRY)
CRITIC_EVALUATIONS = Counter("trisystem_critic_evaluations", "Critic (System Three) verdicts received",
                             ["robot"], registry=REGISTRY)
CRITIC_FRAMES_SKIPPED = Counter("trisystem_critic_frames_skipped", "Frames the Critic never judged because it was "
                                "still busy with an earlier one (frames during a Brain query or a Critic outage "
                                "are not counted); 0 while the Critic keeps up with the robot", ["robot"],
                                registry=REGISTRY)
PREEMPTIONS = Counter("trisystem_preemptions", "Algorithm 1 triggers that preempted execution, by trigger",
                      ["robot", "reason"], registry=REGISTRY)
TRIGGERS_WITHHELD = Counter("trisystem_triggers_withheld", "Critic ticks whose trigger condition held but did not "
                            "preempt: held (rearm_ticks), an <aci> not yet confirmed (aci_confirm), or a completion "
                            "right after a Brain answer (settle_ticks)",
                            ["robot", "reason"], registry=REGISTRY)
BRAIN_NO_PLAN = Counter("trisystem_brain_no_plan", "Brain answers refused as no plan (the model supported no "
                        "subtask with enough probability); the query is asked again", ["robot"], registry=REGISTRY)
CHUNKS_DISCARDED = Counter("trisystem_chunks_discarded", "Action chunks dropped on arrival, by why",
                           ["robot", "reason"], registry=REGISTRY)
CONTROL_OVERRUNS = Counter("trisystem_control_overruns", "Control periods the agent reported as overrun",
                           ["robot"], registry=REGISTRY)
LINK_REFUSALS = Counter("trisystem_link_refusals", "Agents refused on AgentLink and streams ended over a malformed "
                        "message, by why (a bad hello, a robot id already connected, a certificate for another "
                        "robot, a malformed observation)", ["robot", "reason"], registry=REGISTRY)
TLS_REFUSED = Counter("trisystem_tls_refused", "Peers refused on a secured link, by why (link: agent)",
                      ["link", "reason"], registry=REGISTRY)
OBSERVATIONS = Counter("trisystem_observations", "Observations received from each robot", ["robot"],
                       registry=REGISTRY)
FRAME_BYTES = Counter("trisystem_frame_bytes", "Image bytes on the frame path, by link: agent (received from the "
                      "robot), brain, cerebellum, critic (sent in requests: only the cameras each server's Describe "
                      "declares)", ["robot", "link"], registry=REGISTRY)
CRITIC_VALUE = Gauge("trisystem_critic_value", "Latest Critic progress value V_t in [-1, 0]", ["robot"],
                     registry=REGISTRY)
ACTIONS_BUFFERED = Gauge("trisystem_actions_buffered", "Actions the agent reported still buffered", ["robot"],
                         registry=REGISTRY)
EPOCH = Gauge("trisystem_epoch", "Current plan epoch", ["robot"], registry=REGISTRY)
RPC_SECONDS = Histogram("trisystem_rpc_seconds", "Client-side RPC latency to the model servers (monotonic clock)",
                        ["robot", "service", "method"], buckets=RPC_BUCKETS, registry=REGISTRY)
CONTROL_PERIOD_SECONDS = Histogram("trisystem_control_period_seconds", "Control periods the agent reported",
                                   ["robot"], buckets=PERIOD_BUCKETS, registry=REGISTRY)


def exposition() -> bytes:
    """The registry in Prometheus text format."""
    return generate_latest(REGISTRY)
