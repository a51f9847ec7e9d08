"""The relative 6D end-effector action of the native-action baseline (architecture.md §1.4; Cosmos-Predict 2.5's
action conditioning): per transition, the translation and rotation of the end effector in its own frame
at t (rotation as the continuous 6D representation) plus the next gripper command, and its inverse.
Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
  w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
  return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                   2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                   2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1
                  ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
  """Unit quaternion (w, x, y, z), w >= 0. Row k of the symmetric matrix below is 4 q_k q; dividing by
  the row with the largest 4 q_k^2 (Shepperd's method) never divides by a small number."""
  r = lambda i, j: m[..., i, j]  # noqa: E731
  trace = r(0, 0) + r(1, 1) + r(2, 2)
  sq = [1 + trace, 1 + 2 * r(0, 0) - trace, 1 + 2 * r(1, 1) - trace, 1 + 2 * r(2, 2) - trace]
  wx, wy, wz = r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)
  xy, xz, yz = r(0, 1) + r(1, 0), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1)
  rows = np.stack([np.stack(row, -1) for row in ([sq[0], wx, wy, wz], [wx, sq[1], xy, xz],
                                                  [wy, xy, sq[2], yz], [wz, xz, yz, sq[3]])], -2)
  best = np.argmax(np.stack(sq, -1), -1)
  q = np.take_along_axis(rows, best[..., None, None], -2)[..., 0, :]
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  return np.where(q[..., :1] < 0, -q, q)


def relative_ee_action(ee_pose, gripper) -> np.ndarray:
  """[T-1, ..., 10]: per transition t -> t+1, in the end-effector frame at t, the translation
  R_t^T (p_{t+1} - p_t) (3), R_rel = R_t^T R_{t+1} as its first two columns [R_rel[:, 0], R_rel[:, 1]]
  (the continuous 6D rotation representation, 6) and the gripper command at t+1 (1), pairing a
  relative pose with the next gripper state as Cosmos-Predict's action-conditioned datasets do.
  ee_pose[T, ..., 7]: position + quaternion (w, x, y, z); gripper[T, ...]."""
  pose, grip = np.asarray(ee_pose, np.float64), np.asarray(gripper, np.float64)
  if pose.ndim < 2 or pose.shape[-1] != 7 or pose.shape[0] < 2 or grip.shape != pose.shape[:-1]:
    raise ValueError(f"relative_ee_action: expected ee_pose [T >= 2, ..., 7] and gripper [T, ...], got "
                     f"ee_pose {pose.shape} gripper {grip.shape}")
  R = quat_to_matrix(pose[..., 3:])
  R_prev_T = np.swapaxes(R[:-1], -1, -2)
  translation = np.einsum("...ij,...j->...i", R_prev_T, pose[1:, ..., :3] - pose[:-1, ..., :3])
  R_rel = R_prev_T @ R[1:]
  return np.concatenate([translation, R_rel[..., :, 0], R_rel[..., :, 1], grip[1:, ..., None]], -1)


def integrate_ee_action(ee_pose0, action, gripper0) -> tuple[np.ndarray, np.ndarray]:
  """Inverse of `relative_ee_action`: (ee_pose[T, ..., 7] with w >= 0, gripper[T, ...]) from the first
  pose [..., 7], the actions [T-1, ..., 10] and the first gripper command (which no action carries).
  The 6D rotation is orthonormalised by Gram-Schmidt, so slightly noisy actions still give rotations."""
  pose0, action = np.asarray(ee_pose0, np.float64), np.asarray(action, np.float64)
  if pose0.shape[-1:] != (7,) or action.shape[-1:] != (10,) or action.shape[1:-1] != pose0.shape[:-1]:
    raise ValueError(f"integrate_ee_action: expected ee_pose0 [..., 7] and action [T-1, ..., 10] with the "
                     f"same middle axes, got ee_pose0 {pose0.shape} action {action.shape}")
  b1 = action[..., 3:6] / np.linalg.norm(action[..., 3:6], axis=-1, keepdims=True)
  b2 = action[..., 6:9] - np.sum(b1 * action[..., 6:9], -1, keepdims=True) * b1
  b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
  R_rel = np.stack([b1, b2, np.cross(b1, b2)], -1)
  positions, rotations = [pose0[..., :3]], [quat_to_matrix(pose0[..., 3:])]
  for t in range(action.shape[0]):
    positions.append(positions[-1] + np.einsum("...ij,...j->...i", rotations[-1], action[t, ..., :3]))
    rotations.append(rotations[-1] @ R_rel[t])
  poses = np.concatenate([np.stack(positions), matrix_to_quat(np.stack(rotations))], -1)
  return poses, np.concatenate([np.asarray(gripper0, np.float64)[None], action[..., 9]], 0)


def frame_actions(ee_pose, gripper) -> np.ndarray:
  """Per-frame native actions `[T, E * 10]` (numpy float32): frame f >= 1 carries the relative 6D
  end-effector action + gripper of the transition f-1 -> f (`relative_ee_action`),
  frame 0 the zero action. ee_pose `[T, 7]` or `[T, E, 7]` (position + quaternion wxyz), gripper
  `[T]` or `[T, E]`; end effectors are concatenated on the last axis."""
  pose = np.asarray(ee_pose, np.float64)
  if pose.ndim == 2:
    pose, gripper = pose[:, None], np.asarray(gripper)[:, None]
  relative = relative_ee_action(pose, gripper)  # [T-1, E, 10]
  per_frame = np.concatenate([np.zeros_like(relative[:1]), relative], axis=0)
  return per_frame.reshape(per_frame.shape[0], -1).astype(np.float32)
