"""`python -m hydra0_jax.bench flow [--quick] [--iters N]`: the action-flow benchmarks of the foundation
issue, one JSON line per measurement.

(a) `flow.splat`: motion-condition splat, dense reference vs the scatter fast path (bench/flow_splat.py).
(b) `flow.kinematic`: flow for B candidate commands x 81 frames x 1024 points on the 7-DoF arm, MJX in
    one jit vs a CPU loop over the MuJoCo C API (bench/flow_kinematic.py).
"""

from __future__ import annotations

import sys

from hydra0_jax.bench import flow_kinematic, flow_splat


def main(argv: list[str] | None = None) -> None:
  argv = list(sys.argv[1:] if argv is None else argv)
  flow_splat.run(argv)
  flow_kinematic.run(argv)


if __name__ == "__main__":
  main()
