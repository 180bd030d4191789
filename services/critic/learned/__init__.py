"""The learned Critic: Florence-2 trained on twin recordings (labels, model, training, evaluation, serving)."""
