"""The learned-model toolkit every learned backend builds on: Florence-2 construction (``florence2``), the offline
tokenizer (``tokenizer``), camera frames to model input (``tiles``), the training loop (``training``), checkpoints
and their hashes (``checkpoint``), export with a manifest entry (``export``) and the latency bench (``bench``).
A model keeps only what is its own: its labels, its head and decoding, its metrics."""
