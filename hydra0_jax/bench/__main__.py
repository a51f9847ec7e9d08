"""`python -m hydra0_jax.bench NAME [args]`: runs a benchmark suite and prints JSON lines.

Suites are modules of this package exposing `main(argv)`; NAME is the module's name (e.g. `flow`).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import hydra0_jax.bench as bench_pkg

SKIP = {"common", "__main__"}  # helper modules; every other module is a suite


def suites() -> list[str]:
  return sorted(m.name for m in pkgutil.iter_modules(bench_pkg.__path__) if m.name not in SKIP)


def main(argv: list[str]) -> None:
  if not argv or argv[0] in {"-h", "--help"}:
    print(f"usage: python -m hydra0_jax.bench NAME [args]; NAME one of {suites()}")
    return
  name = argv[0]
  if name not in suites():
    raise SystemExit(f"bench: NAME expected one of {suites()}, got {name!r}")
  importlib.import_module(f"hydra0_jax.bench.{name}").main(argv[1:])


if __name__ == "__main__":
  main(sys.argv[1:])
