"""The agent's Prometheus metrics: what its safety layer refused or limited, and how often it held.

Each agent owns a ``CollectorRegistry`` (several agents may share a process in tests); ``start_http`` serves it on
``/metrics`` (``trisystem agent --metrics-port``), which a robot's computer exposes to the lab's Prometheus.

- ``trisystem_agent_chunks_rejected_total{robot,reason}``: chunks never executed. ``malformed`` (the tensor does not
  decode), ``shape``, ``non_finite`` (NaN or inf): the agent holds and reports ``ACTION_REJECTED``; ``stale_epoch``,
  ``out_of_order``, ``elapsed`` (nothing of it left to run): refused by the epoch-aware buffer.
- ``trisystem_agent_actions_limited_total{robot,limit}``: executed actions clamped to a ``joint`` limit or to the
  maximum joint ``speed`` (an action can count under both).
- ``trisystem_agent_ticks_total{robot,outcome}``: execute-loop ticks that ``executed`` an action or ``held``.
"""

from __future__ import annotations

from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, start_http_server

REJECT_REASONS = ("malformed", "shape", "non_finite", "stale_epoch", "out_of_order", "elapsed")
LIMITS = ("joint", "speed")


class AgentMetrics:
    """The counters of one agent, labelled with its robot id."""

    def __init__(self, robot: str) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        rejected = Counter("trisystem_agent_chunks_rejected", "Action chunks the agent did not execute, by why",
                           ["robot", "reason"], registry=self.registry)
        limited = Counter("trisystem_agent_actions_limited", "Executed actions clamped by the safety filter, by "
                          "which limit", ["robot", "limit"], registry=self.registry)
        ticks = Counter("trisystem_agent_ticks", "Execute-loop ticks, by whether an action ran or the robot held",
                        ["robot", "outcome"], registry=self.registry)
        # every series exists from the start at 0, so a rate over a fresh agent is defined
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
