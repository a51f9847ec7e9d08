"""`python -m hydra0_jax.eval`: the evaluation entry point (eval/runner.py)."""

from hydra0_jax.eval.runner import main

if __name__ == "__main__":
  raise SystemExit(main())
