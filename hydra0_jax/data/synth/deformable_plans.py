"""The scripted plans of the deformable tasks (data/synth/deformables.py's rope and cloth): where the grippers
reach, grasp, carry and release, the caption of each plan, and the end-of-episode judgement through the
tasks' predicates. Grasps are physical pinches (fingertips brought to the table around the grasp point);
skill scales the waypoint noise as in tasks.py.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.data.synth.deformables import (TASK_KIND, TASKS, DeformableSpec, cloth_corners, cloth_rest_vertices,
                                               drag_cloth_success, drag_rope_success, flex_id, flex_vertices,
                                               fold_cloth_success, rope_points, rope_rest_points,
                                               straighten_rope_success, supports)


@dataclasses.dataclass
class DeformablePlan(task_lib.Plan):
  point: int = -1  # the rope point / cloth vertex the plan grasps
  other: int = -1  # straighten_rope: the far rope end; fold_cloth: the opposite corner


def fingertip_reach(model: mujoco.MjModel, data: mujoco.MjData, controller: task_lib.Controller) -> np.ndarray:
  """[E] how far each effector's colliding geoms (fingers, hand) reach beyond its site along the site's z
  (the approach axis), at `data`: a pinch puts the site this high above the table."""
  from hydra0_jax.flow.surface import body_subtree

  reach = []
  for eff in controller.effectors:
    site = eff["site"]
    axis, origin = data.site_xmat[site].reshape(3, 3)[:, 2], data.site_xpos[site]
    best = 0.0
    for geom in np.flatnonzero(np.isin(model.geom_bodyid, body_subtree(model, int(model.site_bodyid[site])))):
      if not (model.geom_contype[geom] or model.geom_conaffinity[geom]):
        continue
      rot, size, kind = data.geom_xmat[geom].reshape(3, 3), model.geom_size[geom], int(model.geom_type[geom])
      along = np.abs(rot.T @ axis)
      if kind == mujoco.mjtGeom.mjGEOM_BOX:
        extent = float(along @ size)
      elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        extent = float(size[0] + along[2] * size[1])
      elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        extent = float(along[2] * size[1] + size[0] * np.sqrt(max(0.0, 1.0 - along[2] ** 2)))
      else:
        extent = float(np.max(size))
      best = max(best, float((data.geom_xpos[geom] - origin) @ axis) + extent)
    reach.append(best)
  return np.array(reach)


def _caption(emb, task: str, obj: DeformableSpec, direction: str) -> str:
  s = "" if emb.plural else "s"
  thing = f"the {obj.colour} {obj.kind}"
  where = {"left": "to the left", "right": "to the right"}.get(direction, direction)
  if task in ("drag_rope", "drag_cloth"):
    return f"{emb.noun} drag{s} {thing} {where}"
  if task == "straighten_rope":
    return f"{emb.noun} straighten{s} {thing}"
  return f"{emb.noun} fold{s} {thing} corner to corner"


def _direction_word(vector) -> str:
  names = list(task_lib.DIRECTIONS)
  return names[int(np.argmax([np.dot(vector[:2], task_lib.DIRECTIONS[n]) for n in names]))]


def make_plan(task: str, rng: np.random.Generator, emb, start_sites: np.ndarray, objects: list[DeformableSpec],
              duration: float, reach: np.ndarray, *, skill: float | None = None) -> DeformablePlan:
  """A noisy pinch-and-move plan; start_sites[E, 3] and reach[E] (`fingertip_reach`) at frame 0. skill in
  [0, 1] (1: no waypoint noise) is drawn uniformly unless given."""
  if task not in TASKS or not supports(emb):
    raise ValueError(f"task: expected one of {list(TASKS)} for an embodiment with parallel grippers, "
                     f"got {task!r} for {emb.name}")
  obj = objects[0]
  if obj.kind != TASK_KIND[task]:
    raise ValueError(f"objects[0].kind: expected {TASK_KIND[task]!r} for {task}, got {obj.kind!r}")
  skill = float(rng.uniform()) if skill is None else float(skill)
  if not 0.0 <= skill <= 1.0:
    raise ValueError(f"skill: expected a value in [0, 1], got {skill}")
  sigma = 0.03 * (1.0 - skill) ** 1.5  # the waypoint noise of tasks.make_plan

  def noisy(p, scale=1.0):
    p = np.array(p, float)
    p[:2] += rng.normal(0.0, sigma * scale, 2)
    return p

  other = -1
  direction = str(rng.choice(list(task_lib.DIRECTIONS)))
  unit = np.asarray(task_lib.DIRECTIONS[direction])
  if obj.kind == "rope":
    points = rope_rest_points(obj)
    candidates = [0, obj.segments]
  else:
    points = cloth_rest_vertices(obj)
    candidates = list(cloth_corners(obj)[:, 0])
  # A drag pulls, never pushes (that crumples): the rope by its leading end or its middle, the cloth by its
  # leading corner. Otherwise the effector nearest to a candidate grasps the candidate nearest to it (an
  # end to pull out, a corner to fold over).
  if task.startswith("drag"):
    lead = candidates[int(np.argmax((points[candidates, :2] - obj.pos) @ unit))]
    candidates = [lead if task == "drag_cloth" or rng.uniform() < 0.6 else obj.segments // 2]
  dist = np.linalg.norm(start_sites[:, None, :2] - points[candidates][None, :, :2], axis=-1)
  effector = int(np.argmin(dist.min(1)))
  point = int(candidates[int(np.argmin(dist[effector]))])
  start, tip = start_sites[effector], float(reach[effector])
  target = points[point].copy()
  if obj.kind == "cloth":  # a pinch 1-2 cm inside the corner, so both fingers land on the cloth
    target[:2] += rng.uniform(0.01, 0.02) * (obj.pos - target[:2]) / np.linalg.norm(obj.pos - target[:2])
  if obj.kind == "rope" and point in (0, obj.segments):  # the joint next to the end: the pinch holds two
    target = points[1 if point == 0 else obj.segments - 1]  # segments (one alone slips out under tension)
  # Fingertips 1.5-4.5 mm above the table around a rope (pressed on the table, friction stalls the closing
  # fingers); on the cloth they press through it to the table, and their friction gathers it into the pinch.
  if obj.kind == "rope":
    height = tip + max(rng.uniform(0.0015, 0.0045) + rng.normal(0.0, 0.003 * (1 - skill)), 0.0005)
  else:
    height = tip + rng.uniform(-0.003, 0.002) + rng.normal(0.0, 0.003 * (1 - skill))
  # Half the noise of a block grasp on the thin rope, whose 5-6.5 mm radius a 3 cm miss never touches.
  grasp = noisy([*target[:2], height], 0.5 if obj.kind == "rope" else 1.0)
  lift = rng.uniform(0.012, 0.03)
  if task in ("drag_rope", "drag_cloth"):
    shift = unit * rng.uniform(0.07, 0.12)
    goal = (points[point, :2] if task == "drag_rope" else obj.pos) + shift
    place = noisy([*(grasp[:2] + shift), grasp[2]], 0.7)
    carry = [(0.52, grasp + [0, 0, lift]), (0.8, place + [0, 0, lift]), (0.85, place)]
  elif task == "straighten_rope":
    other = obj.segments if point == 0 else 0
    pull = (points[point, :2] - points[other, :2]) / np.linalg.norm(points[point, :2] - points[other, :2])
    goal = points[other, :2] + pull * obj.length * rng.uniform(0.92, 1.02)
    place = noisy([*(grasp[:2] + goal - points[point, :2]), grasp[2]], 0.7)
    direction = _direction_word(pull)
    carry = [(0.52, grasp + [0, 0, lift]), (0.8, place + [0, 0, lift]), (0.85, place)]
  else:
    other = int(dict(cloth_corners(obj))[point])
    goal = points[other, :2]
    high = rng.uniform(0.05, 0.08)
    over = noisy([*(goal + (points[point, :2] - goal) * rng.uniform(0.0, 0.12)), tip + 4 * obj.radius])
    direction = _direction_word(goal - points[point, :2])
    carry = [(0.55, np.array([*(0.7 * grasp[:2] + 0.3 * over[:2]), tip + high])),
             (0.78, over + [0, 0, 0.5 * high]), (0.85, over)]
  close = rng.uniform(0.34, 0.4)
  # A short dwell moves before the fingers have closed; they need ~0.2 s (0.1 s servo time constant)
  # whatever the episode's length, so short episodes dwell longer and carry faster.
  dwell = rng.uniform(0.03, 0.1) + min(0.2 / duration, 0.2)
  carry[0] = (max(carry[0][0], close + dwell + 0.04), carry[0][1])
  keys = ([(0.0, start, 1.0), (0.18, grasp + [0, 0, 0.07], 1.0), (0.3, grasp, 1.0), (close, grasp, 0.0),
           (close + dwell, grasp, 0.0)] + [(t, p, 0.0) for t, p in carry]
          + [(0.91, carry[-1][1], 1.0), (0.96, carry[-1][1], 1.0), (1.0, carry[-1][1] + [0, 0, 0.04], 1.0)])
  return DeformablePlan(task=task, effector=effector, target=0, goal=np.asarray(goal, float),
                        times=np.array([k[0] for k in keys]) * duration,
                        positions=np.array([k[1] for k in keys], float), grips=np.array([k[2] for k in keys], float),
                        direction=direction, skill=skill, caption=_caption(emb, task, obj, direction),
                        point=point, other=other)


def evaluate(model: mujoco.MjModel, plan: DeformablePlan, objects: list[DeformableSpec], xpos, xmat) -> bool:
  """The plan's success predicate on recorded body poses xpos[T, nbody, 3], xmat[T, nbody, 3, 3]."""
  obj = objects[plan.target]
  if plan.task == "drag_rope":
    return drag_rope_success(rope_points(model, obj, xpos, xmat), plan.point, plan.goal)
  if plan.task == "straighten_rope":
    return straighten_rope_success(rope_points(model, obj, xpos, xmat), obj.length)
  vertices = flex_vertices(model, flex_id(model, obj), xpos, xmat)
  if plan.task == "drag_cloth":
    return drag_cloth_success(vertices, plan.goal)
  return fold_cloth_success(vertices, plan.point, plan.other, obj.length)
