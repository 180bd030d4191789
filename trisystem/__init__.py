"""Tri-System VLA runtime: shared plumbing (contracts, vocabulary, CLI)."""

__version__ = "0.1.0"
