"""Recorded robot states on the host: validation, and one up-to-date `MjData` per frame (MuJoCo C API).

The recorded-data route (paper §2.1: link transforms "obtained from recorded robot states") walks
qpos[T, nq] (and mocap poses for floating bodies) frame by frame for camera poses, body poses, ray casts
and rendering; this is the one place that does it.
"""

from __future__ import annotations

from typing import Iterator

import mujoco
import numpy as np


def check_qpos(model: mujoco.MjModel, qpos, name: str = "qpos") -> np.ndarray:
  """Host-side check of recorded states qpos[T, nq]: shape and finiteness. Returns float64."""
  qpos = np.asarray(qpos, np.float64)
  if qpos.ndim != 2 or qpos.shape[1] != model.nq:
    raise ValueError(f"{name}: expected shape [T, nq={model.nq}], got {qpos.shape}")
  bad = ~np.isfinite(qpos)
  if bad.any():
    t, k = np.argwhere(bad)[0]
    raise ValueError(f"{name}: expected finite values, got {qpos[t, k]} at frame {t}, index {k}")
  return qpos


def _check_mocap(model: mujoco.MjModel, value, name: str, width: int, frames: int):
  if value is None:
    return None
  value = np.asarray(value, np.float64)
  if value.shape != (frames, model.nmocap, width):
    raise ValueError(f"{name}: expected shape [T={frames}, nmocap={model.nmocap}, {width}], got {value.shape}")
  return value


def iter_states(model: mujoco.MjModel, qpos, mocap_pos=None, mocap_quat=None, *,
                cameras: bool = True) -> Iterator[tuple[int, mujoco.MjData]]:
  """Yields (t, data) with `mj_kinematics` done for frame t (+ `mj_flex` when the model has flexes, and
  `mj_comPos` and `mj_camlight` when `cameras`, so body-mounted cameras and lights follow). One MjData is
  reused: copy what you keep."""
  qpos = check_qpos(model, qpos)
  mocap_pos = _check_mocap(model, mocap_pos, "mocap_pos", 3, qpos.shape[0])
  mocap_quat = _check_mocap(model, mocap_quat, "mocap_quat", 4, qpos.shape[0])
  data = mujoco.MjData(model)
  for t in range(qpos.shape[0]):
    data.qpos[:] = qpos[t]
    if mocap_pos is not None:
      data.mocap_pos[:] = mocap_pos[t]
    if mocap_quat is not None:
      data.mocap_quat[:] = mocap_quat[t]
    mujoco.mj_kinematics(model, data)
    if model.nflex:  # flex vertex positions: the renderer draws flexes (cloth) from them, not from bodies
      mujoco.mj_flex(model, data)
    if cameras:
      mujoco.mj_comPos(model, data)
      mujoco.mj_camlight(model, data)
    yield t, data
