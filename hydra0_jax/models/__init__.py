"""Video DiT family (issue 4; DESIGN §1.4, §1.6): layers, attention with 3D RoPE, masks and KV cache."""
