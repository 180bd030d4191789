"""System Three, the Critic: progress bin or <aci> for the active subtask."""
