"""The package's import direction (docs/architecture.md, "Layout"): the shared file helpers import nothing of
the package, the flow layer sits below the models, and neither reads the data layer; the layers above (data,
train, eval, the CLIs) may use everything below them. Every import counts, the ones inside functions too."""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "hydra0_jax"

# layer -> the top-level parts of the package it may import (itself included)
ALLOWED = {
    "files": {"files"},
    "parallel": {"files", "parallel"},  # the mesh and the logical-axis rules the layers annotate with
    "diffusion": {"files", "diffusion"},
    "flow": {"files", "flow"},
    "models": {"files", "parallel", "flow", "diffusion", "models"},
}


def _imports(path: pathlib.Path) -> set[str]:
  """The hydra0_jax parts (`flow`, `data`, ...) a module imports, absolute or relative."""
  tree = ast.parse(path.read_text(), str(path))
  parts = set()
  depth = len(path.relative_to(PACKAGE).parts) - 1  # package depth of the module's own folder
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom):
      if node.level:  # relative: resolve against the module's folder
        base = list(path.relative_to(PACKAGE).parts[:depth])[:max(depth - node.level + 1, 0)]
        module = ".".join(["hydra0_jax", *base] + ([node.module] if node.module else []))
        names = [module] if node.module or base else [f"hydra0_jax.{a.name}" for a in node.names]
      else:
        names = [node.module or ""]
        if node.module == "hydra0_jax":
          names = [f"hydra0_jax.{a.name}" for a in node.names]
    else:
      continue
    for name in names:
      bits = name.split(".")
      if bits[0] == "hydra0_jax" and len(bits) > 1:
        parts.add(bits[1].removesuffix(".py"))
  return parts


def _modules(layer: str) -> list[pathlib.Path]:
  single = PACKAGE / f"{layer}.py"
  return [single] if single.exists() else sorted((PACKAGE / layer).rglob("*.py"))


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_lower_layers_import_nothing_above_them(layer):
  modules = _modules(layer)
  assert modules, layer
  wrong = {str(m.relative_to(PACKAGE)): sorted(_imports(m) - ALLOWED[layer]) for m in modules}
  assert not {m: w for m, w in wrong.items() if w}, f"{layer} may import only {sorted(ALLOWED[layer])}"


def test_the_checker_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
  # A module with an import inside a function and a relative one: both are found.
  fake = tmp_path / "hydra0_jax"
  (fake / "flow").mkdir(parents=True)
  module = fake / "flow" / "m.py"
  module.write_text("from . import tracks\n\ndef f():\n  from hydra0_jax.data import layout\n"
                    "  from ..models import dit\n")
  monkeypatch.setattr(__import__(__name__), "PACKAGE", fake)
  assert _imports(module) == {"flow", "data", "models"}


def test_test_file_names_are_unique():
  # The tests folders are not packages, so pytest imports each file by its base name: two files of one name
  # (tests/test_x.py and tests/models/test_x.py) cannot both be collected in one run.
  tests = pathlib.Path(__file__).resolve().parent
  names = [p.name for p in tests.rglob("test_*.py")]
  assert sorted({n for n in names if names.count(n) > 1}) == []
