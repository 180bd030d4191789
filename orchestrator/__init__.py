"""The orchestrator: Algorithm 1 (critic-guided scheduling), one session per connected robot, the control API.

``scheduler`` is the pure algorithm; ``session`` drives it with real RPCs; ``service`` hosts the AgentLink server and
the control API (``tasks`` documents it); ``http`` serves /metrics, /api/health and the panel; ``cli`` is the process.
"""
