"""Video DiT family (architecture.md §1.4, §1.6): layers, attention with 3D RoPE, masks and KV cache."""
