"""System One, the Cerebellum: turns the active subtask into an action chunk."""
