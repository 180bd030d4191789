"""Plumbing shared by the three model servers: bootstrap, health, metrics, backend registry."""
