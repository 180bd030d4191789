"""The agent's Prometheus metrics: what its safety layer refused or limited, and how often it held.

Each agent owns a ``CollectorRegistry`` (several agents may share a process in tests); ``start_http`` serves it on
``/metrics`` (``trisystem agent --metrics-port``), which a robot's computer exposes to the lab's Prometheus.

- ``trisystem_agent_chunks_rejected_total{robot,reason}``: chunks never executed. ``malformed`` (the tensor does not
  decode), ``shape``, ``non_finite`` (NaN or inf): the agent holds and reports ``ACTION_REJECTED``; ``stale_epoch``,
  ``out_of_order``, ``elapsed`` (nothing of it left to run): refused by the epoch-aware buffer.
- ``trisystem_agent_actions_limited_total{robot,limit}``: executed actions clamped to a ``joint`` limit or to the
  maximum joint ``speed`` (an action can count under both).
- ``trisystem_agent_ticks_total{robot,outcome}``: execute-loop ticks that ``executed`` an action or ``held``.
- ``trisystem_agent_holds_total{robot,cause}``: holds that began, by why the buffer ran dry (``exhausted``: its last
  action ran; ``flushed``: a newer epoch made it stale; ``cleared``: the link was lost, an episode started or
  stopped, a chunk was rejected).
- ``trisystem_agent_hold_delay_seconds{robot}``: from the buffer running dry to the start of the first held tick
  (one control period when the last action ran, less when a flush or a clear came between two ticks).
"""

from __future__ import annotations

from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server

from trisystem.memory import HeapCollector

REJECT_REASONS = ("malformed", "shape", "non_finite", "stale_epoch", "out_of_order", "elapsed")
LIMITS = ("joint", "speed")
DRY_CAUSES = ("exhausted", "flushed", "cleared")
# around the 50 ms control period: a hold on time lands at or below it
HOLD_DELAY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.055, 0.06, 0.075, 0.1, 0.25, 0.5, 1.0)


class AgentMetrics:
    """The counters of one agent, labelled with its robot id."""

    def __init__(self, robot: str) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        HeapCollector(self.registry)
        rejected = Counter("trisystem_agent_chunks_rejected", "Action chunks the agent did not execute, by why",
                           ["robot", "reason"], registry=self.registry)
        limited = Counter("trisystem_agent_actions_limited", "Executed actions clamped by the safety filter, by "
                          "which limit", ["robot", "limit"], registry=self.registry)
        ticks = Counter("trisystem_agent_ticks", "Execute-loop ticks, by whether an action ran or the robot held",
                        ["robot", "outcome"], registry=self.registry)
        holds = Counter("trisystem_agent_holds", "Holds that began, by why the buffer ran dry", ["robot", "cause"],
                        registry=self.registry)
        self.hold_delay = Histogram("trisystem_agent_hold_delay_seconds", "From the buffer running dry to the first "
                                    "held tick", ["robot"], buckets=HOLD_DELAY_BUCKETS,
                                    registry=self.registry).labels(robot=robot)
        # every series exists from the start at 0, so a rate over a fresh agent is defined
        self.holds = {c: holds.labels(robot=robot, cause=c) for c in DRY_CAUSES}
        self.rejected = {r: rejected.labels(robot=robot, reason=r) for r in REJECT_REASONS}
        self.limited = {k: limited.labels(robot=robot, limit=k) for k in LIMITS}
        self.executed = ticks.labels(robot=robot, outcome="executed")
        self.held = ticks.labels(robot=robot, outcome="held")
        self._http: WSGIServer | None = None

    def start_http(self, host: str, port: int) -> int:
        """Serve ``/metrics`` on ``host:port`` (0 picks a free port) from a daemon thread; returns the port."""
        self._http, _ = start_http_server(port, addr=host, registry=self.registry)
        return int(self._http.server_address[1])

    def stop_http(self) -> None:
        """Stop the endpoint (idempotent)."""
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
