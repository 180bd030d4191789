"""The learned Brain: a Florence-2 model trained on the twin's annotated episodes to name the next subtask from
the cameras, the instruction and the short-term memory (paper §3.2), with decoding constrained to the task's
vocabulary."""
