"""System Two, the Brain: names the next subtask."""
