"""`python -m hydra0_jax.bench flow [--quick] [--iters N] [--warmup N]`: the action-flow benchmarks of the
foundation issue, one JSON line per measurement.

(a) `flow.splat`: motion-condition splat, dense reference vs the scatter fast path (bench/flow_splat.py).
(b) `flow.kinematic`: flow for B candidate commands x 81 frames x 1024 points on the 7-DoF arm, MJX in
    one jit vs a CPU loop over the MuJoCo C API, and the command -> physics -> flow rollout
    (bench/flow_kinematic.py). Each suite also runs alone with its own options.
"""

from __future__ import annotations

import argparse
import sys

from hydra0_jax.bench import flow_kinematic, flow_splat


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench flow")
  parser.add_argument("--quick", action="store_true", help="reduced sets (CPU smoke run)")
  parser.add_argument("--iters", type=int, default=None)
  parser.add_argument("--warmup", type=int, default=None)
  args = parser.parse_args(sys.argv[1:] if argv is None else argv)
  common = (["--quick"] if args.quick else []) + [
      f"--{name}={value}" for name, value in (("iters", args.iters), ("warmup", args.warmup)) if value is not None]
  flow_splat.run(common)
  flow_kinematic.run(common)


if __name__ == "__main__":
  main()
