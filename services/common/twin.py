"""What the twin's oracle and scripted backends share: access to the privileged truth, and a warm-up input.

Only backends named oracle/scripted (``Card.reads_privileged``) may use this module; learned backends never read
privileged truth (DESIGN.md §2).
"""

from __future__ import annotations

from robot_agent.robot import PrivilegedTruth, RobotObservation


def require_privileged(obs: RobotObservation, who: str) -> PrivilegedTruth:
    """The observation's privileged truth; ``ValueError`` (INVALID_ARGUMENT) if it has none."""
    if obs.privileged is None:
        raise ValueError(f"observation has no privileged block; the {who} reads the twin's privileged truth "
                         "(only a simulated twin sends it)")
    return obs.privileged


def warmup_observation(scenario: str = "ordered", seed: int = 0) -> RobotObservation:
    """A real twin observation (no rendering: oracles ignore the frames) of ``scenario``'s seeded layout."""
    from robot_agent.twin.env import TablewareEnv, TwinConfig

    env = TablewareEnv(TwinConfig(render=False))
    try:
        return env.reset(scenario, seed)
    finally:
        env.close()
