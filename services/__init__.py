"""The three model servers (Brain, Cerebellum, Critic) and their shared plumbing."""
