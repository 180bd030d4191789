"""Automated subtask annotation (paper §3.5): kinematic keyframes, then subtask grounding by retrieval."""
