"""Per-frame robot targets of the world action model and their per-dimension statistics (paper §2.4
"Inverse mode: world action model": action and state heads trained on "per-dimension normalized targets").

A window's `layout.States` (resampled to the index's rate, data/windows.py) give one target vector per
video frame, zero-padded to a fixed width (the widest embodiment of the mixture) with a mask that is
False on padded dimensions and on frames where the target does not exist:

  actions  "joint_targets"  the commanded joint (actuator) targets [T, nu]: what the controller executes
           "ee_action"      the relative 6D end-effector action + gripper of the transition into each frame
                            (`data.actions.frame_actions`, 10 per end effector); frame 0 has none
  states   "ee_state"       end-effector pose (position + quaternion wxyz) + gripper, 8 per end effector
           "qpos"           the generalised positions [T, nq] (in the built-in corpus these include the
                            objects' free joints, so they are not the robot's state alone)

`target_statistics` computes the per-dimension mean and standard deviation over the stored frames of every
episode that has a window in the given specs (the training windows), over valid entries only; a dimension
that is constant (or never valid) gets std 1, so its normalised target is 0.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from hydra0_jax.data import layout
from hydra0_jax.data.actions import frame_actions
from hydra0_jax.files import is_int

ACTIONS = ("joint_targets", "ee_action")
STATES = ("ee_state", "qpos")
MIN_STD = 1e-6


@dataclasses.dataclass(frozen=True)
class RobotTargets:
  """Which per-frame targets the pipeline adds and their padded widths."""
  action: str = "joint_targets"
  action_dim: int = 12
  state: str = "ee_state"
  state_dim: int = 16

  def __post_init__(self):
    if self.action not in ACTIONS:
      raise ValueError(f"RobotTargets.action: expected one of {ACTIONS}, got {self.action!r}")
    if self.state not in STATES:
      raise ValueError(f"RobotTargets.state: expected one of {STATES}, got {self.state!r}")
    for name in ("action_dim", "state_dim"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"RobotTargets.{name}: expected a positive integer, got {value!r}")


def frame_values(states: layout.States, kind: str) -> tuple[np.ndarray, np.ndarray]:
  """(values `[T, D]` float32, frame_valid `[T]` bool) of one target kind (module docstring)."""
  t = int(np.shape(states.qpos)[0])
  valid = np.ones(t, bool)
  if kind == "joint_targets":
    values = np.asarray(states.joint_targets, np.float64)
  elif kind == "qpos":
    values = np.asarray(states.qpos, np.float64)
  elif kind == "ee_state":
    pose, grip = np.asarray(states.ee_pose, np.float64), np.asarray(states.gripper, np.float64)
    values = np.concatenate([pose, grip[..., None]], axis=-1).reshape(t, -1)
  elif kind == "ee_action":

    values = np.asarray(frame_actions(states.ee_pose, states.gripper), np.float64) if t >= 2 else np.zeros((t, 0))
    valid[0] = False  # no transition into the first frame
  else:
    raise ValueError(f"kind: expected one of {ACTIONS + STATES}, got {kind!r}")
  return values.astype(np.float32), valid


def padded(states: layout.States, kind: str, width: int) -> tuple[np.ndarray, np.ndarray]:
  """(values `[T, width]` float32, mask `[T, width]` bool): `frame_values` zero-padded to `width`."""
  values, valid = frame_values(states, kind)
  if values.shape[1] > width:
    raise ValueError(f"{kind}: expected at most {width} dimensions (the configured width), got {values.shape[1]}")
  out = np.zeros((values.shape[0], width), np.float32)
  out[:, :values.shape[1]] = values
  mask = np.zeros((values.shape[0], width), bool)
  mask[:, :values.shape[1]] = valid[:, None]
  return out, mask


def target_arrays(states: layout.States, targets: RobotTargets) -> dict[str, np.ndarray]:
  """The pipeline's per-sample fields: target_actions / target_action_mask `[T, action_dim]`, target_states /
  target_state_mask `[T, state_dim]`."""
  actions, action_mask = padded(states, targets.action, targets.action_dim)
  values, state_mask = padded(states, targets.state, targets.state_dim)
  return dict(target_actions=actions, target_action_mask=action_mask, target_states=values,
              target_state_mask=state_mask)


def _moments(arrays: Sequence[tuple[np.ndarray, np.ndarray]], width: int) -> tuple[np.ndarray, np.ndarray]:
  count, total, squares = np.zeros(width), np.zeros(width), np.zeros(width)
  for values, mask in arrays:
    values = np.where(mask, values.astype(np.float64), 0.0)
    count += mask.sum(0)
    total += values.sum(0)
    squares += np.square(values).sum(0)
  mean = total / np.maximum(count, 1)
  std = np.sqrt(np.maximum(squares / np.maximum(count, 1) - np.square(mean), 0.0))
  return mean, np.where(std > MIN_STD, std, 1.0)


def target_statistics(episodes: Sequence[tuple[str, str]], targets: RobotTargets) -> dict[str, np.ndarray]:
  """{"action_mean", "action_std", "state_mean", "state_std"} (float32, per padded dimension) over the
  stored frames of `episodes` ((root, episode_id) pairs), valid entries only (module docstring)."""
  if not episodes:
    raise ValueError("episodes: expected at least one (root, episode_id) to compute target statistics from, got none")
  actions, states = [], []
  for root, episode_id in episodes:
    episode = layout.read_episode(root, episode_id, cameras=[], load_video=False, load_extras=False)
    actions.append(padded(episode.states, targets.action, targets.action_dim))
    states.append(padded(episode.states, targets.state, targets.state_dim))
  (a_mean, a_std), (s_mean, s_std) = _moments(actions, targets.action_dim), _moments(states, targets.state_dim)
  return {k: np.asarray(v, np.float32) for k, v in
          dict(action_mean=a_mean, action_std=a_std, state_mean=s_mean, state_std=s_std).items()}
