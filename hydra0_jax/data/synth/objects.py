"""Rigid objects of the built-in corpus: blocks and cylinders with random sizes and named colours (paper §3).

Each object is a free body `obj<i>` with one geom `obj<i>_geom` resting on the table top (z = 0); its
colour name feeds the caption templates. The deformables (kinds "rope" and "cloth", body `obj<i>` too)
live in deformables.py; `objects_xml` hands their specs over.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Named colours: caption words must match what the video shows.
COLOURS = {"red": (0.85, 0.12, 0.1), "blue": (0.1, 0.3, 0.88), "green": (0.12, 0.68, 0.2),
           "yellow": (0.92, 0.82, 0.1), "orange": (0.95, 0.5, 0.08), "purple": (0.55, 0.2, 0.75)}
KINDS = ("block", "cylinder")


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  name: str  # body name
  kind: str  # "block" | "cylinder"
  colour: str
  half_size: tuple[float, float, float]  # box half extents; cylinder (radius, radius, half height)
  pos: tuple[float, float]  # xy on the table
  yaw: float

  @property
  def half_height(self) -> float:
    return self.half_size[2]

  @property
  def geom(self) -> str:
    return f"{self.name}_geom"


def random_objects(rng: np.random.Generator, count: int, workspace, *, min_gap: float = 0.09,
                   kinds=KINDS) -> list[ObjectSpec]:
  """`count` objects of distinct colours, xy uniform in workspace ((x0, x1), (y0, y1)), at least
  `min_gap` apart (rejection sampling; the workspace is much larger than count * gap)."""
  if not 1 <= count <= len(COLOURS):
    raise ValueError(f"count: expected 1..{len(COLOURS)} objects, got {count}")
  colours = rng.choice(list(COLOURS), size=count, replace=False)
  (x0, x1), (y0, y1) = workspace
  placed: list[np.ndarray] = []
  specs = []
  for i in range(count):
    for _ in range(200):
      xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
      if all(np.linalg.norm(xy - p) >= min_gap for p in placed):
        break
    placed.append(xy)
    kind = str(rng.choice(list(kinds)))
    if kind == "block":
      half = (float(rng.uniform(0.018, 0.028)), float(rng.uniform(0.018, 0.028)), float(rng.uniform(0.018, 0.03)))
    else:
      radius = float(rng.uniform(0.016, 0.024))
      half = (radius, radius, float(rng.uniform(0.02, 0.035)))
    specs.append(ObjectSpec(name=f"obj{i}", kind=kind, colour=str(colours[i]), half_size=half,
                            pos=(float(xy[0]), float(xy[1])), yaw=float(rng.uniform(-np.pi, np.pi))))
  return specs


def objects_xml(specs: list[ObjectSpec]) -> tuple[str, str]:
  """(asset materials, worldbody bodies) MJCF fragments."""
  assets, bodies = [], []
  for spec in specs:
    if spec.kind not in KINDS:  # a rope or cloth (deformables imports this module, hence the late import)
      from hydra0_jax.data.synth.deformables import deformable_xml

      asset, body = deformable_xml(spec)
      assets.append(asset)
      bodies.append(body)
      continue
    r, g, b = COLOURS[spec.colour]
    assets.append(f'<material name="{spec.name}_mat" rgba="{r} {g} {b} 1"/>')
    if spec.kind == "block":
      shape = f'type="box" size="{spec.half_size[0]} {spec.half_size[1]} {spec.half_size[2]}"'
    else:
      shape = f'type="cylinder" size="{spec.half_size[0]} {spec.half_size[2]}"'
    bodies.append(f"""
    <body name="{spec.name}" pos="{spec.pos[0]} {spec.pos[1]} {spec.half_height}" euler="0 0 {spec.yaw}">
      <freejoint name="{spec.name}_free"/>
      <geom name="{spec.geom}" {shape} mass="0.05" material="{spec.name}_mat" contype="2" conaffinity="3"
            friction="1.0 0.01 0.001" condim="4"/>
    </body>""")
  return "".join(assets), "".join(bodies)


def object_positions(model, data, specs: list[ObjectSpec]) -> np.ndarray:
  """[len(specs), 3] world positions of the objects' bodies at `data` (forward-evaluated)."""
  import mujoco

  ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in specs]
  return np.array([data.xpos[i] for i in ids]).reshape(len(specs), 3)
