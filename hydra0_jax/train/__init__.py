"""Training: `python -m hydra0_jax.train --config configs/NAME.py [--config.key=value ...]` (architecture.md §2).

config.py (every key and its default), objective.py (flow matching), step.py (train state and step),
data.py (corpus, index, device batches), loop.py (`run`, the phases), evaluate.py (held-out samples
and metrics), logs.py (progress, JSONL, TensorBoard).
"""
