"""Scripted, noisy tasks of the built-in corpus: plans, a C-API controller, success predicates, captions.

Paper §3 trains on interaction episodes with success labels; here each episode runs one task (reach,
push to a goal, pick and place; the rope and cloth tasks of deformables.py reuse the plan, controller and
simulation below) with a waypoint plan for one end effector. The plan's skill varies per
episode (waypoint noise up to several cm, grasp height and timing jitter), so both successes and
failures occur, and the success label comes from the simulator state by a predicate per task.

Control goes through MuJoCo's C API (MJX is slow on CPU): arm effectors track their waypoint with one
damped-least-squares differential-IK step per video frame (the closed-loop law of `flow.command`, with a
point-down wrist term instead of a full orientation), mocap effectors move their body linearly over the
frame's physics substeps.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from hydra0_jax.data.synth.embodiments import Embodiment
from hydra0_jax.data.synth.objects import ObjectSpec

RIGID_TASKS = ("reach", "push", "pick_place")
# Rope and cloth tasks: plans, predicates and captions in deformables.py (parallel grippers only).
DEFORMABLE_TASKS = ("drag_rope", "straighten_rope", "drag_cloth", "fold_cloth")
TASKS = RIGID_TASKS + DEFORMABLE_TASKS
# Directions from the robot's point of view: the robots face +x, so +y is their left.
DIRECTIONS = {"left": (0.0, 1.0), "right": (0.0, -1.0), "forward": (1.0, 0.0), "backward": (-1.0, 0.0)}
REACH_TOL, PLACE_TOL, LIFT_MIN = 0.03, 0.045, 0.03


# ------------------------------------------------------------------------------- success predicates


def reach_success(ee_final, goal, *, tol: float = REACH_TOL) -> bool:
  """The end effector ends within `tol` (m) of the goal point."""
  return bool(np.linalg.norm(np.asarray(ee_final, float) - np.asarray(goal, float)) < tol)


def push_success(object_xyz, goal_xy, half_height: float, *, tol: float = PLACE_TOL) -> bool:
  """The object's final xy is within `tol` of the goal and it is still on the table (not tipped off)."""
  object_xyz = np.asarray(object_xyz, float)
  on_table = abs(object_xyz[-1, 2] - half_height) < 0.5 * half_height + 0.01
  return bool(np.linalg.norm(object_xyz[-1, :2] - np.asarray(goal_xy, float)) < tol and on_table)


def pick_place_success(object_xyz, goal_xy, half_height: float, *, tol: float = PLACE_TOL,
                       lift: float = LIFT_MIN) -> bool:
  """object_xyz[T, 3]: lifted by `lift` at some frame, then resting on the table within `tol` of the goal.

  A push along the table that happens to end on the goal is not a pick and place, hence the lift.
  """
  object_xyz = np.asarray(object_xyz, float)
  lifted = object_xyz[:, 2].max() > half_height + lift
  return bool(lifted and push_success(object_xyz, goal_xy, half_height, tol=tol))


# ------------------------------------------------------------------------------------------ plans


@dataclasses.dataclass
class Plan:
  task: str
  effector: int  # index into the embodiment's effectors
  target: int  # index of the object the task is about
  goal: np.ndarray  # reach: [3] point; push / pick_place: [2] xy
  times: np.ndarray  # [K] seconds
  positions: np.ndarray  # [K, 3] waypoints of the effector's site
  grips: np.ndarray  # [K] grip command, 1 open, 0 closed (linear between waypoints)
  direction: str
  skill: float
  caption: str

  def at(self, time: float) -> tuple[np.ndarray, float]:
    pos = np.array([np.interp(time, self.times, self.positions[:, k]) for k in range(3)])
    grip = float(np.interp(time, self.times, self.grips))  # ramps: a step would slap the fingers shut
    return pos, grip


def _caption(emb: Embodiment, task: str, obj: ObjectSpec, direction: str) -> str:
  thing = f"the {obj.colour} {obj.kind}"
  s = "" if emb.plural else "s"
  es = "" if emb.plural else "es"
  if task == "reach":
    return f"{emb.noun} reach{es} toward {thing}"
  where = {"left": "to the left", "right": "to the right", "forward": "forward", "backward": "backward"}[direction]
  if task == "push":
    return f"{emb.noun} push{es} {thing} {where}"
  return f"{emb.noun} pick{s} up {thing} and place{s} it {where}"


def make_plan(task: str, rng: np.random.Generator, emb: Embodiment, start_sites: np.ndarray,
              objects: list[ObjectSpec], duration: float, *, skill: float | None = None) -> Plan:
  """A noisy waypoint plan for `task`; start_sites[E, 3] are the effectors' frame-0 positions. skill in
  [0, 1] (1: no waypoint noise) is drawn uniformly unless given (the draw is made either way, so the
  later draws of the generator do not depend on it)."""
  if task not in emb.tasks:
    raise ValueError(f"task: expected one of {emb.name}'s tasks {list(emb.tasks)}, got {task!r}")
  target = int(rng.integers(len(objects)))
  obj = objects[target]
  xy = np.asarray(obj.pos)
  effector = int(np.argmin(np.linalg.norm(start_sites[:, :2] - xy, axis=1)))
  start = start_sites[effector]
  drawn = float(rng.uniform())
  skill = drawn if skill is None else float(skill)
  if not 0.0 <= skill <= 1.0:
    raise ValueError(f"skill: expected a value in [0, 1], got {skill}")
  sigma = 0.03 * (1.0 - skill) ** 1.5  # waypoint noise: ~3 cm for the clumsiest, none for the best

  def noisy(p, scale=1.0):
    p = np.array(p, float)
    p[:2] += rng.normal(0.0, sigma * scale, 2)
    return p

  direction = str(rng.choice(list(DIRECTIONS)))
  unit = np.asarray(DIRECTIONS[direction])
  hh, radius = obj.half_height, max(obj.half_size[:2])
  grip_open = 1.0
  if task == "reach":
    goal = np.array([*xy, 2 * hh + rng.uniform(0.03, 0.07)])
    aim = noisy(goal, 1.3)
    keys = [(0.0, start, grip_open), (0.7, aim, grip_open), (1.0, aim, grip_open)]
    goal_out = goal
  elif task == "push":
    distance = rng.uniform(0.06, 0.11)
    goal_xy = xy + unit * distance
    low = max(hh, 0.018)
    pre = np.array([*(xy - unit * (radius + 0.04)), low])
    through = np.array([*(goal_xy - unit * (radius + 0.012)), low])
    closed = emb.push_grip  # parallel grippers push closed; a hand pushes with straight fingers
    keys = [(0.0, start, closed), (0.3, noisy(pre + [0, 0, 0.07]), closed), (0.45, noisy(pre), closed),
            (0.9, noisy(through, 0.5), closed), (1.0, noisy(through, 0.5), closed)]
    goal_out = goal_xy
  else:
    distance = rng.uniform(0.08, 0.13)
    goal_xy = xy + unit * distance
    grasp = noisy([*xy, max(hh * rng.uniform(0.6, 1.2), 0.012)])
    place = noisy([*goal_xy, hh + 0.015])
    close_t = rng.uniform(0.36, 0.42)
    dwell = rng.uniform(0.02, 0.12)  # too short a dwell lifts before the fingers have closed
    keys = [(0.0, start, grip_open), (0.2, grasp + [0, 0, 0.08], grip_open), (0.33, grasp, grip_open),
            (close_t, grasp, 0.0), (close_t + dwell, grasp, 0.0), (0.66, grasp + [0, 0, 0.1], 0.0),
            (0.8, place + [0, 0, 0.03], 0.0), (0.86, place, 0.0), (0.9, place, grip_open),
            (1.0, place + [0, 0, 0.07], grip_open)]
    goal_out = goal_xy
  times = np.array([k[0] for k in keys]) * duration
  return Plan(task=task, effector=effector, target=target, goal=np.asarray(goal_out, float), times=times,
              positions=np.array([k[1] for k in keys], float), grips=np.array([k[2] for k in keys], float),
              direction=direction, skill=skill, caption=_caption(emb, task, obj, direction))


# ------------------------------------------------------------------------------------- controller


def _id(model, kind, name: str) -> int:
  index = mujoco.mj_name2id(model, kind, name)
  if index < 0:
    raise ValueError(f"{kind.name}: expected {name!r} in the model, got none")
  return index


class Controller:
  """Per-frame control of an embodiment's effectors through the C API."""

  def __init__(self, model: mujoco.MjModel, emb: Embodiment, *, damping: float = 0.05, max_step: float = 0.06):
    self.model, self.damping, self.max_step = model, damping, max_step
    act, site, body = mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY
    self.effectors = []
    for eff in emb.effectors:
      acts = [_id(model, act, a) for a in eff.arm_actuators]
      joints = [int(model.actuator_trnid[a, 0]) for a in acts]
      self.effectors.append(dict(
          site=_id(model, site, eff.site), acts=np.array(acts, int),
          qadr=np.array([model.jnt_qposadr[j] for j in joints], int),
          dadr=np.array([model.jnt_dofadr[j] for j in joints], int),
          lower=np.array([model.jnt_range[j, 0] if model.jnt_limited[j] else -np.inf for j in joints]),
          upper=np.array([model.jnt_range[j, 1] if model.jnt_limited[j] else np.inf for j in joints]),
          mocap=int(model.body_mocapid[_id(model, body, eff.mocap_body)]) if eff.mocap_body else -1,
          grip=[(_id(model, act, a), lo_open, closed) for a, lo_open, closed in eff.grip],
          follower=self._follower(model, eff),
          point_down=eff.point_down))

  @staticmethod
  def _follower(model, eff) -> int:
    """qpos address of the free joint of the body carrying a mocap effector's site (-1: none)."""
    if not eff.mocap_body:
      return -1
    body = int(model.site_bodyid[_id(model, mujoco.mjtObj.mjOBJ_SITE, eff.site)])
    joint = int(model.body_jntadr[body])
    if joint < 0 or int(model.jnt_type[joint]) != int(mujoco.mjtJoint.mjJNT_FREE):
      raise ValueError(f"effector {eff.site!r}: expected its body to have a free joint (welded to the mocap), got none")
    return int(model.jnt_qposadr[joint])

  def ik_step(self, data: mujoco.MjData, index: int, target) -> np.ndarray:
    """Joint targets of one damped-least-squares step toward `target` (data forward-evaluated)."""
    eff, model = self.effectors[index], self.model
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, eff["site"])
    err = np.asarray(target, float) - data.site_xpos[eff["site"]]
    norm = np.linalg.norm(err)
    err = err * min(1.0, self.max_step / max(norm, 1e-9))
    J = jacp[:, eff["dadr"]]
    if eff["point_down"]:
      z_axis = data.site_xmat[eff["site"]].reshape(3, 3)[:, 2]
      err = np.concatenate([err, np.cross(z_axis, [0.0, 0.0, -1.0])])
      J = np.concatenate([J, jacr[:, eff["dadr"]]])
    dq = J.T @ np.linalg.solve(J @ J.T + self.damping ** 2 * np.eye(J.shape[0]), err)
    return np.clip(data.qpos[eff["qadr"]] + dq, eff["lower"], eff["upper"])

  def mocap_target(self, data: mujoco.MjData, index: int, target) -> np.ndarray:
    """The mocap body position that puts the effector's site at `target` (orientation held)."""
    eff = self.effectors[index]
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, data.mocap_quat[eff["mocap"]])
    # The site sits on the welded body, whose pose equals the mocap's once the weld has converged.
    return np.asarray(target, float) - rotation.reshape(3, 3) @ self.model.site_pos[eff["site"]]

  def set_grip(self, data: mujoco.MjData, index: int, grip: float) -> None:
    for actuator, open_value, closed_value in self.effectors[index]["grip"]:
      data.ctrl[actuator] = closed_value + grip * (open_value - closed_value)

  def gripper_reading(self, data: mujoco.MjData, index: int) -> float:
    """The recorded gripper command: finger opening (m) for a parallel gripper, the grip command for a
    hand (1 open), 0 without a gripper."""
    grip = self.effectors[index]["grip"]
    if not grip:
      return 0.0
    actuator, open_value, closed_value = grip[0]
    if len(grip) == 1:
      return float(data.ctrl[actuator])
    return float((data.ctrl[actuator] - closed_value) / (open_value - closed_value))

  def place_start(self, data: mujoco.MjData, targets, *, iterations: int = 60) -> None:
    """Moves every effector to its frame-0 target kinematically (IK iterations / mocap), servos on it."""
    model = self.model
    for _ in range(iterations):
      mujoco.mj_kinematics(model, data)
      for k, eff in enumerate(self.effectors):
        if eff["mocap"] >= 0:
          data.mocap_pos[eff["mocap"]] = self.mocap_target(data, k, targets[k])
          data.qpos[eff["follower"]:eff["follower"] + 3] = data.mocap_pos[eff["mocap"]]
          data.qpos[eff["follower"] + 3:eff["follower"] + 7] = data.mocap_quat[eff["mocap"]]
        else:
          data.qpos[eff["qadr"]] = self.ik_step(data, k, targets[k])
    mujoco.mj_forward(model, data)
    for eff in self.effectors:
      data.ctrl[eff["acts"]] = data.qpos[eff["qadr"]]


def simulate(model: mujoco.MjModel, data: mujoco.MjData, controller: Controller, plan: Plan, holds,
             num_frames: int, fps: float) -> dict[str, np.ndarray]:
  """Runs the plan for `num_frames` video frames; returns per-frame qpos, ctrl, mocap, ee poses, grippers.

  holds[E, 3]: where the effectors that the plan does not move stay. The command set at frame t acts
  over frames t -> t+1 (as in flow.command), so the state at t depends on commands before t only.
  """
  substeps = int(round(1.0 / (fps * model.opt.timestep)))
  num_eff = len(controller.effectors)
  out = {k: [] for k in ("qpos", "ctrl", "mocap_pos", "mocap_quat", "ee_pose", "gripper")}
  for t in range(num_frames):
    mujoco.mj_forward(model, data)
    target_time = (t + 1) / fps
    mocap_from, mocap_to = data.mocap_pos.copy(), data.mocap_pos.copy()
    for k, eff in enumerate(controller.effectors):
      target, grip = plan.at(target_time) if k == plan.effector else (holds[k], plan.grips[0])
      if eff["mocap"] >= 0:
        mocap_to[eff["mocap"]] = controller.mocap_target(data, k, target)
      else:
        data.ctrl[eff["acts"]] = controller.ik_step(data, k, target)
      controller.set_grip(data, k, grip)
    out["qpos"].append(data.qpos.copy())
    out["ctrl"].append(data.ctrl.copy())
    out["mocap_pos"].append(data.mocap_pos.copy())
    out["mocap_quat"].append(data.mocap_quat.copy())
    poses = []
    for eff in controller.effectors:
      quat = np.zeros(4)
      mujoco.mju_mat2Quat(quat, data.site_xmat[eff["site"]])
      poses.append(np.concatenate([data.site_xpos[eff["site"]], quat]))
    out["ee_pose"].append(np.array(poses))
    out["gripper"].append(np.array([controller.gripper_reading(data, k) for k in range(num_eff)]))
    if t == num_frames - 1:
      break
    for step in range(substeps):
      if model.nmocap:
        data.mocap_pos[:] = mocap_from + (step + 1) / substeps * (mocap_to - mocap_from)
      mujoco.mj_step(model, data)
  return {k: np.asarray(v, np.float64) for k, v in out.items()}


def evaluate(plan: Plan, result: dict, object_xyz: np.ndarray, objects: list[ObjectSpec]) -> bool:
  """The plan's success predicate on the simulated episode; object_xyz[T, M, 3]."""
  obj = objects[plan.target]
  if plan.task == "reach":
    return reach_success(result["ee_pose"][-1, plan.effector, :3], plan.goal)
  if plan.task == "push":
    return push_success(object_xyz[:, plan.target], plan.goal, obj.half_height)
  return pick_place_success(object_xyz[:, plan.target], plan.goal, obj.half_height)
