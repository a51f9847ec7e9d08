"""Deformable objects of the built-in corpus: a rope and a cloth, their tasks, predicates and exact tracks.

Paper §3 keeps "mainly deformable-object interaction data (cloth, cable, rope, bag, and paper)"; the corpus
(architecture.md §1.10) ships two deformables, both stable at its 2.5 ms `implicitfast` step with grippers on them:

  - **rope**: a chain of capsule bodies joined by damped ball joints. MuJoCo 4.0 removed
    `<composite type="cable">`; its successor, the 1D flexcomp rod, needs the `discrete` integrator (the
    docs: "implicit and implicitfast are not supported for 1D rod elasticity"), which would change every
    other episode's physics. Ordinary bodies need neither, and the geometry-aware route of §2.1 tracks them
    unchanged: a query pixel attaches to the capsule that the segmentation shows.
  - **cloth**: a 2D `<flexcomp type="grid">` with edge equality constraints (no bending stiffness: a towel).
    A grid of bodies cannot close its loops without an equality per cell; the flex is MuJoCo's cloth. The
    renderer draws the flex surface itself (segmentation type mjOBJ_FLEX, no geom), so a query pixel on it
    attaches to the triangle under it: barycentric weights of the closest mid-surface point plus the residual
    in the triangle's frame, moved with the vertex bodies' recorded poses, then projected and depth-tested
    like every other track (data/synth/flex_tracks.py).

Tasks (for embodiments whose effectors are all parallel grippers): drag the rope by an end or its middle
to a goal, straighten an S-curved rope, drag the cloth by a corner, fold it corner to corner. Grasps are
physical pinches (fingertips brought to the table around the grasp point, as pick and place grasps a
block); skill scales the waypoint noise as in tasks.py, so grasps slip or miss and both outcomes occur. The
plans, their captions and the end-of-episode judgement are in deformable_plans.py.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.data.synth.objects import COLOURS, ObjectSpec

KINDS = ("rope", "cloth")
TASKS = task_lib.DEFORMABLE_TASKS
TASK_KIND = {"drag_rope": "rope", "straighten_rope": "rope", "drag_cloth": "cloth", "fold_cloth": "cloth"}
STRAIGHT_FRACTION = 0.85  # straighten_rope: end-to-end distance over the rope's length at the end
FOLD_TOL = 0.3  # fold_cloth: corner-to-corner distance over the cloth's side at the end
RESTING = 0.035  # m: a rope end or cloth corner below this height lies on the table (or the cloth)
_SALT = 11  # the deformable draw's own generator, [seed, index, _SALT]: rigid episodes keep their draws


@dataclasses.dataclass(frozen=True)
class DeformableSpec(ObjectSpec):
  """half_size: rope (length / 2, radius, radius), cloth (side / 2, side / 2, radius); pos its centre."""

  segments: int = 0  # rope: capsule bodies; cloth: vertices per side
  bends: tuple[float, ...] = ()  # rope: rest yaw of each of the segments - 1 ball joints (rad)

  @property
  def radius(self) -> float:
    return self.half_size[2]

  @property
  def length(self) -> float:  # rope length, cloth side
    return 2.0 * self.half_size[0]


def supports(emb) -> bool:
  """Deformable tasks need a pinch: every effector a parallel gripper (one grip actuator)."""
  return all(len(eff.grip) == 1 for eff in emb.effectors)


def draw_task(seed: int, index: int, emb, share: float) -> str | None:
  """The deformable task of episode `index` (None: a rigid one), from its own generator."""
  rng = np.random.default_rng([int(seed), int(index), _SALT])
  if not supports(emb) or not rng.uniform() < share:
    return None
  return str(rng.choice(list(TASKS)))


# ------------------------------------------------------------------------------------ objects


def _rotate(xy, yaw: float) -> np.ndarray:
  c, s = np.cos(yaw), np.sin(yaw)
  return np.asarray(xy, float) @ np.array([[c, s], [-s, c]])


def _chain(spec: DeformableSpec) -> np.ndarray:
  """[segments + 1, 2] joint points of the rest rope in its own frame, starting at the origin."""
  step = spec.length / spec.segments
  angles = np.concatenate([[0.0], np.cumsum(spec.bends)])
  return np.concatenate([[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(angles), np.sin(angles)], -1), 0)])


def rope_rest_points(spec: DeformableSpec) -> np.ndarray:
  """[segments + 1, 3] world points of the rope at rest: the segments' ends, centred on spec.pos."""
  chain = _chain(spec)
  chain -= 0.5 * (chain[1:] + chain[:-1]).mean(0)
  return np.concatenate([_rotate(chain, spec.yaw) + spec.pos, np.full((len(chain), 1), spec.radius)], -1)


def cloth_rest_vertices(spec: DeformableSpec) -> np.ndarray:
  """[n * n, 3] world vertices of the flat cloth in flexcomp grid order (vertex i * n + j at (x_i, y_j))."""
  n = spec.segments
  ticks = (np.arange(n) - (n - 1) / 2) * spec.length / (n - 1)
  local = np.stack(np.meshgrid(ticks, ticks, indexing="ij"), -1).reshape(-1, 2)
  return np.concatenate([_rotate(local, spec.yaw) + spec.pos, np.full((n * n, 1), spec.radius)], -1)


def cloth_corners(spec: DeformableSpec) -> np.ndarray:
  """Vertex ids of the four corners, each followed by its opposite: [[a, opposite(a)], ...]."""
  n = spec.segments
  return np.array([[0, n * n - 1], [n * n - 1, 0], [n - 1, n * (n - 1)], [n * (n - 1), n - 1]])


def _wave(segments: int, amplitude: float, periods: float, phase: float) -> tuple[float, ...]:
  # Segment k's yaw is amplitude * sin(2 pi periods (k + 1/2) / segments + phase): with whole periods and
  # no phase the end segments run along the chord, so a pinch across them and a pull along it work.
  angles = amplitude * np.sin(2 * np.pi * periods * (np.arange(segments) + 0.5) / segments + phase)
  return tuple(float(b) for b in np.diff(angles))


def random_rope(rng: np.random.Generator, name: str, colour: str, workspace, *, straighten: bool) -> DeformableSpec:
  """A rope along the robots' x axis (±0.4 rad: the fingers close along world y), mildly curved for
  dragging, S-curved to an end-to-end distance of 45-65 % of its length for straightening."""
  length, radius = rng.uniform(0.2, 0.28), rng.uniform(0.005, 0.0065)
  segments = int(np.clip(round(length / 0.016), 12, 18))
  if straighten:
    target = rng.uniform(0.45, 0.65)
    # Chord ratio of the wave = J0(amplitude): bisect the monotone branch below the first zero.
    low, high = 0.0, 2.4
    for _ in range(40):
      mid = 0.5 * (low + high)
      spec = DeformableSpec(name, "rope", colour, (length / 2, radius, radius), (0.0, 0.0), 0.0, segments,
                            _wave(segments, mid, 1.0, 0.0))
      chain = _chain(spec)
      low, high = (mid, high) if np.linalg.norm(chain[-1]) / length > target else (low, mid)
    bends = _wave(segments, rng.choice([-1.0, 1.0]) * 0.5 * (low + high), 1.0, 0.0)
  else:
    bends = _wave(segments, rng.uniform(0.0, 0.5), float(rng.choice([0.5, 1.0])), rng.uniform(-0.3, 0.3))
  (x0, x1), (y0, y1) = workspace
  spec = DeformableSpec(name, "rope", colour, (length / 2, radius, radius), (0.0, 0.0), 0.0, segments, bends)
  chain = _chain(spec)
  chord = np.arctan2(chain[-1, 1], chain[-1, 0])
  yaw = rng.uniform(-0.4, 0.4) - chord + (np.pi if rng.uniform() < 0.5 else 0.0)
  centre = (rng.uniform(x0, x1), rng.uniform(y0 + 0.04, y1 - 0.04))
  return dataclasses.replace(spec, pos=(float(centre[0]), float(centre[1])), yaw=float(yaw))


def random_cloth(rng: np.random.Generator, name: str, colour: str, workspace) -> DeformableSpec:
  side, radius = rng.uniform(0.12, 0.17), rng.uniform(0.004, 0.005)
  (x0, x1), (y0, y1) = workspace
  centre = (float(rng.uniform(x0, x1)), float(rng.uniform(y0 + 0.03, y1 - 0.03)))
  return DeformableSpec(name, "cloth", colour, (side / 2, side / 2, radius), centre,
                        float(rng.uniform(-np.pi / 4, np.pi / 4)), 8)


def random_deformable(rng: np.random.Generator, task: str, workspace) -> list[DeformableSpec]:
  """The object list of a deformable episode: the task's rope or cloth alone, `obj0`, a random colour."""
  if task not in TASK_KIND:
    raise ValueError(f"task: expected one of {list(TASKS)}, got {task!r}")
  colour = str(rng.choice(list(COLOURS)))
  if TASK_KIND[task] == "rope":
    return [random_rope(rng, "obj0", colour, workspace, straighten=task == "straighten_rope")]
  return [random_cloth(rng, "obj0", colour, workspace)]


def deformable_xml(spec: DeformableSpec) -> tuple[str, str]:
  """(asset material, worldbody body) MJCF fragments of a rope or cloth."""
  r, g, b = COLOURS[spec.colour]
  asset = f'<material name="{spec.name}_mat" rgba="{r} {g} {b} 1"/>'
  radius = spec.radius
  if spec.kind == "cloth":
    spacing = spec.length / (spec.segments - 1)
    # Stiff contacts (solref 5 ms, twice the step) with condim 6: a pinch between two finger pads must resist
    # rolling and twisting of the few vertices it holds. Friction 1: MuJoCo takes the larger of two geoms',
    # so the fingers' 1.5 holds the pinch while the table's 1 resists the drag (2 tore the cloth out).
    return asset, f"""
    <body name="{spec.name}" pos="{spec.pos[0]} {spec.pos[1]} {radius + 5e-4}" euler="0 0 {spec.yaw}">
      <flexcomp name="{spec.name}" type="grid" count="{spec.segments} {spec.segments} 1" dim="2"
                spacing="{spacing} {spacing} {spacing}" radius="{radius}" material="{spec.name}_mat" mass="0.03">
        <edge equality="true" damping="0.005"/>
        <contact condim="6" selfcollide="none" contype="2" conaffinity="3" friction="1 0.01 0.001" solref="0.005 1"/>
      </flexcomp>
    </body>"""
  if spec.kind != "rope":
    raise ValueError(f"spec.kind: expected one of {list(KINDS)}, got {spec.kind!r}")
  step = spec.length / spec.segments
  start = rope_rest_points(spec)[0]
  mass = 600.0 * np.pi * radius**2 * step  # ~600 kg/m^3: a light cotton rope

  def geom(k: int) -> str:
    # Stiff contacts (solref 5 ms): soft ones let a pinched capsule squeeze out of the fingers when pulled.
    return (f'<geom name="{spec.name}_geom{k}" type="capsule" fromto="0 0 0 {step} 0 0" size="{radius}" '
            f'mass="{mass}" material="{spec.name}_mat" contype="2" conaffinity="3" condim="4" '
            f'friction="1.2 0.01 0.001" solref="0.005 1" solimp="0.95 0.99 0.001"/>')
  body = (f'<body name="{spec.name}" pos="{start[0]} {start[1]} {radius + 5e-4}" euler="0 0 {spec.yaw}">'
          f'<freejoint name="{spec.name}_free"/>{geom(0)}')
  for k in range(1, spec.segments):
    # A limp rope: joint damping (implicit under implicitfast) and no spring, which would pull back toward
    # qpos0, the curved rest pose, and so give the rope a memory of its initial shape.
    body += (f'<body name="{spec.name}_{k}" pos="{step} 0 0" euler="0 0 {spec.bends[k - 1]}">'
             f'<joint name="{spec.name}_j{k}" type="ball" damping="2e-4" armature="1e-7"/>{geom(k)}')
  return asset, body + "</body>" * spec.segments


# ---------------------------------------------------------------------------------- sim state


def rope_bodies(model: mujoco.MjModel, spec: DeformableSpec) -> np.ndarray:
  """[segments] body ids of the rope, from its first segment to its last."""
  names = [spec.name] + [f"{spec.name}_{k}" for k in range(1, spec.segments)]
  ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in names])
  if (ids < 0).any():
    raise ValueError(f"rope {spec.name!r}: expected bodies {names[0]}..{names[-1]} in the model, some are missing")
  return ids


def rope_points(model: mujoco.MjModel, spec: DeformableSpec, xpos, xmat) -> np.ndarray:
  """[T, segments + 1, 3]: the segments' start points (body origins) and the last segment's end."""
  ids = rope_bodies(model, spec)
  xpos, xmat = np.asarray(xpos), np.asarray(xmat)
  end = xpos[:, ids[-1]] + xmat[:, ids[-1], :, 0] * (spec.length / spec.segments)
  return np.concatenate([xpos[:, ids], end[:, None]], axis=1)


def flex_vertices(model: mujoco.MjModel, flex: int, xpos, xmat) -> np.ndarray:
  """[..., nvert, 3] world vertices of flex `flex` from body poses xpos[..., nbody, 3], xmat[..., nbody, 3, 3]."""
  first, count = int(model.flex_vertadr[flex]), int(model.flex_vertnum[flex])
  body = model.flex_vertbodyid[first:first + count]
  xpos, xmat = np.asarray(xpos), np.asarray(xmat)
  return xpos[..., body, :] + np.einsum("...nij,nj->...ni", xmat[..., body, :, :], model.flex_vert[first:first + count])


def flex_id(model: mujoco.MjModel, spec: DeformableSpec) -> int:
  index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, spec.name)
  if index < 0:
    raise ValueError(f"cloth {spec.name!r}: expected a flex of that name in the model, got none")
  return int(index)


# ---------------------------------------------------------------------------- success predicates


def drag_rope_success(points, index: int, goal_xy, *, tol: float = task_lib.PLACE_TOL) -> bool:
  """points[T, P, 3]: rope point `index` ends within `tol` (xy) of the goal."""
  points = np.asarray(points, float)
  return bool(np.linalg.norm(points[-1, index, :2] - np.asarray(goal_xy, float)) < tol)


def straighten_rope_success(points, length: float, *, fraction: float = STRAIGHT_FRACTION) -> bool:
  """points[T, P, 3]: the ends finish at least fraction * length apart, both back on the table (released:
  a rope held up by one end is straight without having been straightened)."""
  points = np.asarray(points, float)
  return bool(np.linalg.norm(points[-1, -1] - points[-1, 0]) >= fraction * length
              and max(points[-1, 0, 2], points[-1, -1, 2]) < RESTING)


def drag_cloth_success(vertices, goal_xy, *, tol: float = task_lib.PLACE_TOL) -> bool:
  """vertices[T, V, 3]: the cloth's centroid ends within `tol` (xy) of the goal."""
  vertices = np.asarray(vertices, float)
  return bool(np.linalg.norm(vertices[-1, :, :2].mean(0) - np.asarray(goal_xy, float)) < tol)


def fold_cloth_success(vertices, corner: int, opposite: int, side: float, *, tol: float = FOLD_TOL) -> bool:
  """vertices[T, V, 3]: `corner` ends within tol * side of the `opposite` corner and low (released onto
  the cloth, not held above it)."""
  vertices = np.asarray(vertices, float)
  return bool(np.linalg.norm(vertices[-1, corner] - vertices[-1, opposite]) < tol * side
              and vertices[-1, corner, 2] < RESTING)
