"""Success judged from a video alone: the task object's points tracked in the image, lifted to 3-D by the
known camera and the table, then the task's own success predicate (paper §2.4 "Forward mode", app.
"Open-loop policy evaluation"; docs/architecture.md "Open-loop policy evaluation").

The paper's judge is a human rater blinded to the policy. Here the judge is geometric, so that it can be
run on a thousand generated videos and its own error measured on the ground-truth ones:

1. What the judge may know is what a real evaluator knows before the rollout: the first observation
   (RGB-D frame 0 and the target object's mask in it), the camera's calibration (K, T_CW, fixed camera),
   the task (its goal and tolerances, the target's resting height) and the robot's executed end-effector
   trajectory (the same trajectory the action flow is made from). It never sees the simulator's object
   state after frame 0. `make_spec` collects these from a simulated rollout into a JSON-able `JudgeSpec`.
2. `judge_video` tracks the target's frame-0 pixels through the video (the fallback Lucas-Kanade tracker
   of flow/video.py, forward-backward checked) and, per frame, decides between two hypotheses with the
   tracked points still held:
     rest    the object lies on the table: each point is where its camera ray meets the horizontal
             plane at the point's frame-0 height;
     carried the object moves rigidly with the end effector since the frame of closest approach (the
             grasp): point = ee(t) + (X_i - ee(t_grasp)).
   The carried hypothesis is taken when the effector is at least `lift` above its grasp height and the
   tracked pixels are closer to the carried projection than to the rest hypothesis' pixels for the same
   object displacement at table height (the robot dragging it along the table). The object's path is
   the frame-0 key point plus the median point displacement (rest) or the effector's displacement
   (carried). For drag_rope a third hypothesis, dragged: after the grasp, tracked pixels closer to the
   key point moved with the effector in the table plane than to their frame-0 place mean the grasped
   point follows the effector (its path: the effector's table-plane displacement). On the recorded
   rollouts of the policy evaluation it lifted the judge's agreement with the reference from Pearson
   0.85 to 0.93 (docs/results.md, 2026-12-25).
3. The path goes through the task's predicate (data/synth/tasks.py, deformables.py): push and pick and
   place on the object centre, drag_rope on the grasped rope point.

A video in which the object's points are lost before the end leaves the judge undecided (None); the
evaluation reports how often. The blob tracker (`track_blob`, the default for the built-in corpus' objects)
looks for a lost object at its frame-0 place and where it would be had it moved with the effector since the
grasp (dragged or carried), and takes it back where enough of its colour is found there and the move passes
the contact gate; a rope's own colour around its grasped point is not counted as background. On a new scene
seed these lifted the judge's agreement with the simulator from Pearson 0.91 to 0.96 and cut its MAE from
10.6 to 6.1 pp, and a still video (frame 0 repeated) is judged a success in no rollout (docs/results.md,
2026-12-25).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from hydra0_jax.data.synth import deformables
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.eval.tracking import track_video

JUDGED_TASKS = ("push", "pick_place", "drag_rope")
ROPE_RADIUS = 0.025  # m: frame-0 rope pixels within this of the grasped rope point are its query points
MIN_POINTS = 3  # tracked points needed at a frame to decide it
ROPE_OWN_COLOUR = 10.0  # Lab: ring colours this near a rope's own are the rest of the rope, not background
CONTACT = 0.08  # m: the blob tracker moves an object only while the effector is this near it (xy)


@dataclasses.dataclass(frozen=True)
class JudgeSpec:
  """What the judge knows about one rollout on one camera (module docstring, item 1).

  task, goal [2] xy (m), half_height (m: the target's resting centre height; the rope point's for a rope),
  key0 [3] the target's frame-0 centre (rope: the grasped point), query_uv [N, 2] frame-0 pixels on the
  target (architecture.md §3), points [N, 3] their world positions (frame-0 depth), ee [T, 3] the executing
  effector's world positions, K [3, 3], T_CW [4, 4], size (W, H) of the camera image."""

  task: str
  goal: np.ndarray
  half_height: float
  key0: np.ndarray
  query_uv: np.ndarray
  points: np.ndarray
  ee: np.ndarray
  K: np.ndarray
  T_CW: np.ndarray
  size: tuple[int, int]

  def to_json(self) -> dict:
    return {f.name: (np.asarray(getattr(self, f.name)).tolist() if isinstance(getattr(self, f.name), np.ndarray)
                     else getattr(self, f.name)) for f in dataclasses.fields(self)}

  @classmethod
  def from_json(cls, record: Mapping, where: str = "judge spec") -> "JudgeSpec":
    names = [f.name for f in dataclasses.fields(cls)]
    missing = [n for n in names if n not in record]
    if missing:
      raise ValueError(f"{where}: expected keys {names}, missing {missing}")
    arrays = {n: np.asarray(record[n], np.float64) for n in ("goal", "key0", "query_uv", "points", "ee", "K", "T_CW")}
    spec = cls(task=str(record["task"]), half_height=float(record["half_height"]),
               size=(int(record["size"][0]), int(record["size"][1])), **arrays)
    spec.check(where)
    return spec

  def check(self, where: str = "judge spec") -> None:
    if self.task not in JUDGED_TASKS:
      raise ValueError(f"{where}: task: expected one of {JUDGED_TASKS}, got {self.task!r}")
    shapes = dict(goal=(2,), key0=(3,), K=(3, 3), T_CW=(4, 4))
    for name, shape in shapes.items():
      if np.shape(getattr(self, name)) != shape:
        raise ValueError(f"{where}: {name}: expected shape {shape}, got {np.shape(getattr(self, name))}")
    n = np.shape(self.query_uv)[0] if np.ndim(self.query_uv) == 2 else -1
    if np.shape(self.query_uv) != (n, 2) or np.shape(self.points) != (n, 3):
      raise ValueError(f"{where}: query_uv / points: expected [N, 2] / [N, 3], got {np.shape(self.query_uv)} / "
                       f"{np.shape(self.points)}")
    if np.ndim(self.ee) != 2 or np.shape(self.ee)[1] != 3:
      raise ValueError(f"{where}: ee: expected [T, 3], got {np.shape(self.ee)}")

  def fit(self, size: tuple[int, int]) -> "JudgeSpec":
    """The spec for a video of `size` (W, H): resize-to-cover and centre crop as the data pipeline fits
    streams to the model (data/pipeline.py `crop_transform`)."""
    from hydra0_jax.data.pipeline import crop_transform

    size = (int(size[0]), int(size[1]))
    if size == tuple(self.size):
      return self
    (rw, rh), (ox, oy) = crop_transform(self.size, size)
    sx, sy = rw / self.size[0], rh / self.size[1]
    scale = np.array([[sx, 0.0, -ox], [0.0, sy, -oy], [0.0, 0.0, 1.0]])
    uv = self.query_uv * np.array([sx, sy]) - np.array([ox, oy])
    return dataclasses.replace(self, K=scale @ self.K, query_uv=uv, size=size)


# ------------------------------------------------------------------------------------------ geometry


def project(K, T_CW, points) -> np.ndarray:
  """[..., 3] world -> [..., 2] pixels (float64; points in front of the camera)."""
  p = np.einsum("ij,...j->...i", T_CW[:3, :3], points) + T_CW[:3, 3]
  q = np.einsum("ij,...j->...i", K, p)
  return q[..., :2] / q[..., 2:3]


def ray_plane(K, T_CW, uv, height) -> np.ndarray:
  """[..., 3] where the camera rays through pixels uv[..., 2] meet the planes z = height[...]."""
  R, t = T_CW[:3, :3], T_CW[:3, 3]
  centre = -R.T @ t
  rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(K).T @ R  # R^T K^-1 x
  scale = (np.asarray(height) - centre[2]) / np.where(np.abs(rays[..., 2]) > 1e-12, rays[..., 2], 1e-12)
  return centre + scale[..., None] * rays


def ray_distance(K, T_CW, uv, point) -> float:
  """Distance (m) of a world point from the camera ray through pixel uv [2] (in front of the camera)."""
  R, t = T_CW[:3, :3], T_CW[:3, 3]
  centre = -R.T @ t
  ray = R.T @ np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0])
  ray /= np.linalg.norm(ray)
  offset = np.asarray(point, np.float64) - centre
  return float(np.linalg.norm(offset - max(offset @ ray, 0.0) * ray))


# ------------------------------------------------------------------------------------------- the judge


@dataclasses.dataclass
class Verdict:
  success: bool | None  # None: undecided (the target's points are lost)
  path: np.ndarray  # [T, 3] the estimated key-point path
  carried: np.ndarray  # [T] bool frames judged carried
  tracked: np.ndarray  # [T] int points held per frame


def grasp_frame(spec: JudgeSpec) -> int:
  """The frame of the effector's closest approach to the target's key point: the grasp."""
  return int(np.argmin(np.linalg.norm(spec.ee - spec.key0, axis=1)))


def estimate_path(spec: JudgeSpec, tracks, visible, *, lift: float = 1.2 * task_lib.LIFT_MIN,
                  min_points: int = MIN_POINTS) -> Verdict:
  """The key point's path from tracked pixels tracks[T, N, 2] / visible[T, N] (module docstring, item 2)."""
  tracks, visible = np.asarray(tracks, np.float64), np.asarray(visible, bool)
  num_frames = tracks.shape[0]
  if spec.ee.shape[0] != num_frames:
    raise ValueError(f"judge: ee: expected the video's {num_frames} frames, got {spec.ee.shape[0]}")
  X = spec.points
  grasp = grasp_frame(spec)
  offsets = X - spec.ee[grasp]
  path = np.repeat(spec.key0[None], num_frames, axis=0)
  carried = np.zeros(num_frames, bool)
  held = visible.sum(1)
  for t in range(num_frames):
    ok = visible[t]
    if ok.sum() < min_points:
      path[t] = path[t - 1] if t else spec.key0
      continue
    on_table = ray_plane(spec.K, spec.T_CW, tracks[t, ok], X[ok, 2])
    shift = np.median(on_table - X[ok], axis=0)
    rest = spec.key0 + np.array([shift[0], shift[1], 0.0])
    lifted = t > grasp and spec.ee[t, 2] - spec.ee[grasp, 2] >= lift
    if lifted or (t > grasp and spec.task == "drag_rope"):
      move = spec.ee[t] - spec.ee[grasp]
      carry_px = project(spec.K, spec.T_CW, spec.ee[t] + offsets[ok])
      drag_px = project(spec.K, spec.T_CW, X[ok] + np.array([move[0], move[1], 0.0]))
      err_carry = np.median(np.linalg.norm(tracks[t, ok] - carry_px, axis=1))
      err_drag = np.median(np.linalg.norm(tracks[t, ok] - drag_px, axis=1))
      err_rest = np.median(np.linalg.norm(tracks[t, ok] - tracks[0, ok], axis=1))
      if lifted and err_carry < min(err_drag, err_rest):
        carried[t] = True
        path[t] = spec.key0 + move
        continue
      if spec.task == "drag_rope" and err_drag < err_rest:
        # The grasped rope point is dragged: it follows the effector in the table plane. The drag lifts
        # the effector 1-4 cm, under `lift`, so the carried test above rarely applies; and the few pixels
        # of a thin rope track short of the point (the blob lags), so the effector's move is its path.
        carried[t] = True
        path[t] = spec.key0 + np.array([move[0], move[1], 0.0])
        continue
    path[t] = rest
  return Verdict(success=None, path=path, carried=carried, tracked=held)


def travel(verdict: Verdict) -> float | None:
  """How far (m, in the table plane) the judged key point ends from where it started: the object's motion
  that the judge read off the video, None when its path has no finite ends. Compared between a generated
  video and the ground truth it measures whether a world model moved the object at all."""
  path = np.asarray(verdict.path, np.float64)
  if path.ndim != 2 or len(path) < 2 or not np.all(np.isfinite(path[[0, -1], :2])):
    return None
  return float(np.linalg.norm(path[-1, :2] - path[0, :2]))


def predicate(spec: JudgeSpec, path) -> bool:
  """The task's success predicate on the key point's path [T, 3]."""
  if spec.task == "push":
    return task_lib.push_success(path, spec.goal, spec.half_height)
  if spec.task == "pick_place":
    return task_lib.pick_place_success(path, spec.goal, spec.half_height)
  return deformables.drag_rope_success(path[:, None], 0, spec.goal)


def judge_tracks(spec: JudgeSpec, tracks, visible, *, min_points: int = MIN_POINTS, **options) -> Verdict:
  """Verdict from tracks of the spec's query points (e.g. exact ones, to test the geometry alone)."""
  verdict = estimate_path(spec, tracks, visible, min_points=min_points, **options)
  tail = verdict.tracked[-max(1, len(verdict.tracked) // 4):]
  if not (tail >= min_points).any():  # lost for the last quarter of the video: undecided
    return verdict
  verdict.success = predicate(spec, verdict.path)
  return verdict


LIGHTNESS_WEIGHT = 0.35  # shadows and shading change lightness far more than chroma


def _lab(frame) -> np.ndarray:
  """CIE Lab (OpenCV's 8-bit scaling) with the lightness axis scaled by LIGHTNESS_WEIGHT."""
  import cv2

  lab = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2LAB).astype(np.float64)
  lab[..., 0] *= LIGHTNESS_WEIGHT
  return lab


def track_blob(video, query_uv, *, iterations: int = 4, max_colour: float = 40.0, min_share: float = 0.1,
               ring_colours: int = 24, gate=None, reacquire=None, reacquire_share: float = 0.5,
               own_colour: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
  """A colour mean-shift tracker of one object: (centre [T, 2] pixels, held [T] bool).

  The object's colour is the mean CIE Lab colour of its frame-0 pixels `query_uv[N, 2]`; the background's
  are `ring_colours` k-means centres of the frame-0 pixels of a ring around it (1.4 to 2.4 object radii).
  Per frame, a pixel belongs to the object when its colour is nearer the object's than every background
  colour and within `max_colour` of it; a window (the object's radius + 2 px) moves to the centroid of
  the object pixels inside it, `iterations` times, starting where the last frame ended. A frame with
  fewer than `min_share` of frame 0's object pixels in the window is not held (the window stays), and
  so is a move that `gate(t, old, new)` (pixels) refuses. A frame not held tries the windows
  `reacquire(t)` proposes (pixels), in order: the first with at least `reacquire_share` of frame 0's object
  pixels that the gate lets through is held. `own_colour` > 0 drops the background colours within that
  distance of the object's (the rest of a rope is the same object). Frame 0's window is run to its fixed
  point first, so a still video gives a still centre even on an elongated object."""
  import cv2

  video = np.asarray(video)
  uv = np.asarray(query_uv, np.float64)
  num_frames, height, width, _ = video.shape
  centre0 = uv.mean(0)
  radius = max(float(np.linalg.norm(uv - centre0, axis=1).max()), 1.5) + 2.0
  reach = int(np.ceil(2.5 * radius)) + 2  # the crop around the window that the frame's search can reach

  def crop(frame, centre):
    u0, v0 = int(np.floor(centre[0])) - reach, int(np.floor(centre[1])) - reach
    u1, v1 = max(min(u0 + 2 * reach + 1, width), 0), max(min(v0 + 2 * reach + 1, height), 0)
    u0, v0 = min(max(u0, 0), width), min(max(v0, 0), height)
    lab = _lab(frame[v0:v1, u0:u1]) if u1 > u0 and v1 > v0 else np.zeros((0, 0, 3))
    rows, cols = np.mgrid[v0:v1, u0:u1]
    return lab, cols + 0.5, rows + 0.5

  lab0, cu, cv = crop(video[0], centre0)
  pick = np.clip(np.floor(uv).astype(int), 0, [width - 1, height - 1])
  colour = _lab(video[0])[pick[:, 1], pick[:, 0]].mean(0)
  dist0 = np.hypot(cu - centre0[0], cv - centre0[1])
  ring = lab0[(dist0 > 1.4 * radius) & (dist0 < 2.4 * radius)].astype(np.float32)
  if len(ring) > ring_colours:
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, _, ring = cv2.kmeans(ring, ring_colours, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
  ring = np.asarray(ring, np.float64)
  if own_colour > 0:  # the object's own colour around it (the rest of a rope): not the background
    ring = ring[np.linalg.norm(ring - colour, axis=-1) >= own_colour]

  def object_pixels(lab):
    d_obj = np.linalg.norm(lab - colour, axis=-1)
    d_bg = np.min(np.linalg.norm(lab[..., None, :] - ring, axis=-1), axis=-1) if len(ring) else np.inf
    return (d_obj < d_bg) & (d_obj < max_colour)

  def shift(frame, start):
    lab, u, v = crop(frame, start)
    mask = object_pixels(lab)
    window, count = start.copy(), 0
    for _ in range(iterations):
      here = mask & (np.hypot(u - window[0], v - window[1]) < radius)
      count = int(here.sum())
      if count == 0:
        break
      window = np.array([u[here].mean(), v[here].mean()])
    return window, count

  # The frame-0 window run to its fixed point: on an elongated object (a rope) mean shift keeps sliding
  # along it, which a still video would otherwise read as motion.
  window, base = centre0.copy(), 0
  for _ in range(8):
    moved, base = shift(video[0], window)
    done = np.linalg.norm(moved - window) < 0.05
    window = moved
    if done:
      break
  base = max(base, 1)
  centres, held = np.repeat(window[None], num_frames, 0), np.ones(num_frames, bool)
  for t in range(1, num_frames):
    proposal, count = shift(video[t], window)
    held[t] = count >= min_share * base
    if not held[t] and reacquire is not None:
      for guess in reacquire(t):
        found, n = shift(video[t], np.asarray(guess, np.float64))
        if n >= reacquire_share * base and (gate is None or gate(t, window, found)):
          proposal, held[t] = found, True
          break
    if held[t] and gate is not None and not gate(t, window, proposal):
      proposal = window
    if held[t]:
      window = proposal
    centres[t] = window
  return centres, held


TRACKERS = ("blob", "lucas_kanade")


def judge_video(spec: JudgeSpec, video, *, tracker: str = "blob", **options) -> Verdict:
  """Verdict from a video uint8 [T, H, W, 3] alone (with the spec fitted to its size). tracker "blob"
  (`track_blob`, for the built-in corpus' uniformly coloured objects, whose few pixels give a
  point tracker no texture) follows the object's centre; "lucas_kanade" tracks every query point
  (textured objects; eval/tracking.py). options go to the tracker."""
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
    raise ValueError(f"judge_video: video: expected uint8 [T, H, W, 3], got {video.dtype} {video.shape}")
  if tracker not in TRACKERS:
    raise ValueError(f"judge_video: tracker: expected one of {TRACKERS}, got {tracker!r}")
  spec = spec.fit((video.shape[2], video.shape[1]))
  if len(spec.query_uv) < MIN_POINTS:
    return Verdict(None, np.repeat(spec.key0[None], len(video), 0), np.zeros(len(video), bool),
                   np.zeros(len(video), int))
  if tracker == "lucas_kanade":
    tracks, visible = track_video(video, spec.query_uv, **options)
    return judge_tracks(spec, tracks, visible)
  point = spec.points.mean(0, keepdims=True)
  centre0 = spec.query_uv.mean(0)
  start = project(spec.K, spec.T_CW, point)

  def contact(t, old, new):
    """An object moves only with the effector near it: the effector within CONTACT (m) of the camera ray
    through the moved object (the object then lies near the effector on the table or in its grip), or a
    move under a pixel (tracking noise)."""
    if np.linalg.norm(new - old) < 1.0:
      return True
    return bool(ray_distance(spec.K, spec.T_CW, new - centre0 + start[0], spec.ee[t]) < CONTACT)

  grasp = grasp_frame(spec)

  def reacquire(t):
    """Where to look for a lost object: its frame-0 place (it did not move), then where it would be had it
    moved with the effector since the grasp, dragged along the table or carried (the effector's motion is
    the replayed command, which the judge knows)."""
    if t <= grasp:
      return [centre0]
    move = spec.ee[t] - spec.ee[grasp]
    dragged = project(spec.K, spec.T_CW, point + np.array([move[0], move[1], 0.0]))[0]
    carried = project(spec.K, spec.T_CW, point + move)[0]
    return [centre0] + [g - start[0] + centre0 for g in (dragged, carried)]

  if spec.task == "drag_rope":
    options = {"own_colour": ROPE_OWN_COLOUR, **options}
  centre, held = track_blob(video, spec.query_uv, gate=contact, reacquire=reacquire, **options)
  # One point: the mean frame-0 world point, seen at its projection and moved by the blob's shift.
  single = dataclasses.replace(spec, points=point, query_uv=start)
  tracks = start[None] + (centre - centre[0])[:, None]
  return judge_tracks(single, tracks, held[:, None], min_points=1)


# ------------------------------------------------------------------------------- the spec of a rollout


def make_spec(sim, camera: str, depth0, segmentation0, K, T_CW, *, max_points: int = 64, seed: int = 0) -> JudgeSpec:
  """The judge's knowledge of a simulated rollout (`generate.Simulated`) on a fixed camera, from the
  frame-0 depth [H, W] (m) and geom segmentation [H, W] (-1 none) of that camera."""
  import mujoco

  model, plan, specs = sim.model, sim.plan, sim.specs
  if sim.task not in JUDGED_TASKS:
    raise ValueError(f"judge: task: expected one of {JUDGED_TASKS}, got {sim.task!r}")
  if np.ndim(T_CW) != 2:
    raise ValueError(f"judge: camera {camera!r}: expected a fixed camera (T_CW [4, 4]), got {np.shape(T_CW)}")
  target = specs[plan.target]
  body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, target.name)
  if sim.task == "drag_rope":
    bodies = deformables.rope_bodies(model, target)
    key0 = deformables.rope_points(model, target, sim.xpos[:1], sim.xmat[:1])[0, plan.point]
    half_height = float(key0[2])
  else:
    bodies = np.array([body])
    key0 = np.asarray(sim.xpos[0, body], np.float64)
    half_height = float(target.half_height)
  geoms = np.flatnonzero(np.isin(model.geom_bodyid, bodies))
  depth0, segmentation0 = np.asarray(depth0, np.float64), np.asarray(segmentation0)
  rows, cols = np.nonzero(np.isin(segmentation0, geoms) & (depth0 > 0))
  uv = np.stack([cols + 0.5, rows + 0.5], axis=-1).astype(np.float64)
  K, T_CW = np.asarray(K, np.float64), np.asarray(T_CW, np.float64)
  R, t = T_CW[:3, :3], T_CW[:3, 3]
  z = depth0[rows, cols]
  cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=-1)
  world = (cam - t) @ R
  if sim.task == "drag_rope":
    near = np.linalg.norm(world - key0, axis=1) < ROPE_RADIUS
    uv, world = uv[near], world[near]
  if len(uv) > max_points:
    keep = np.sort(np.random.default_rng(seed).choice(len(uv), max_points, replace=False))
    uv, world = uv[keep], world[keep]
  ee = np.asarray(sim.result["ee_pose"][:, plan.effector, :3], np.float64)
  height, width = depth0.shape
  return JudgeSpec(task=sim.task, goal=np.asarray(plan.goal, np.float64)[:2], half_height=half_height,
                   key0=np.asarray(key0, np.float64), query_uv=uv, points=world, ee=ee, K=K, T_CW=T_CW,
                   size=(int(width), int(height)))
