"""The loopback defaults of a local stack (``docs/architecture.md``, "Processes and ports"), in one place; every
one can be overridden."""

HOST = "127.0.0.1"
HTTP_PORT = 8700  # orchestrator: panel, REST API, /metrics
LINK_PORT = 8701  # orchestrator: AgentLink gRPC, dialled by the robot agents
BRAIN_PORT = 8711
CEREBELLUM_PORT = 8712
CRITIC_PORT = 8713
METRICS_OFFSET = 1000  # a model server's /metrics listens on its port + 1000
ROBOT_ID = "twin-0"  # the robot of a local twin stack


def address(port: int, host: str = HOST) -> str:
    """``host:port``."""
    return f"{host}:{port}"


# The header the orchestrator sends on an AgentLink stream once it accepted the agent's hello; a refusal comes as a
# status without it (``orchestrator.admission``, ``robot_agent.link``).
LINK_ACCEPTED_HEADER = ("trisystem-link", "accepted")
