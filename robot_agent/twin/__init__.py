"""The MuJoCo twin of the bimanual ALOHA tableware cell (paper §4.1): scene, task truth, scenarios, scripted expert.

Modules: ``scene`` (arms, table, cameras), ``tableware`` (objects), ``scenarios`` (seeded layouts), ``task``
(success, fallen detection, oracle Brain/Critic logic), ``env`` (``TablewareEnv``), ``expert`` (``ExpertPlanner``),
``faults``, ``episode`` (``run_expert_episode``) and ``robot`` (``TwinRobot``, the agent's ``Robot``).
"""
