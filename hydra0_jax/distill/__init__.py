"""Few-step distillation of the causal world model (self-forcing DMD2, paper §2.3; architecture.md §1.7)."""
