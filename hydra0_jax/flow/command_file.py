"""The command file of `python -m hydra0_jax.generate --command FILE.json` (paper §2.1 deployment).

A JSON object (README "Forward prediction" documents it with an example):

  mode         "ee_delta" (default "joint" when absent) or "joint"
  commands     [T, width] rows, or [B, T, width] candidates; row t acts over video frames t -> t+1, so T rows
               give T + 1 frames (T a multiple of the codec's temporal stride, 4)
  site         the end-effector site (default: the embodiment's first end effector)
  gripper      the actuator of the last column, or null for none (default: the effector's one grip actuator)
  rotation     false: ee_delta rows are [dx, dy, dz, gripper]; true: [dx, dy, dz, rx, ry, rz, gripper]
  closed_loop  true (CLIK: deltas integrate into a reference pose, the error is fed back); arms only
  damping      0.05, the damped-least-squares lambda (m, rad); arms only
  substeps     physics steps per video frame (default: 1 / (fps * timestep))

ee_delta rows are per-frame deltas of the end-effector site in the world frame: translation in metres,
rotation an axis-angle vector in radians about the site (world axes), the gripper an absolute actuator
target (the parallel grippers' finger opening in metres, 0 closed). joint rows are absolute position
targets, one per actuator in the model's order. `read_command` parses and validates one for a model.
"""

from __future__ import annotations

import numpy as np

from hydra0_jax.files import read_json
from hydra0_jax.flow.command_spec import CommandSpec, check_commands

COMMAND_KEYS = ("mode", "commands", "site", "gripper", "rotation", "closed_loop", "damping", "substeps")


def read_command(source, model, *, fps: float, site: str, gripper: str | None,
                 frame_multiple: int = 4) -> tuple[CommandSpec, np.ndarray]:
  """(CommandSpec, commands [B, T, width] float32) from a command file's path (or its dict) for `model`.

  site / gripper are the defaults of the file's keys; `frame_multiple` is what T must be a multiple of.
  Errors are ValueErrors that start with the file's path.
  """
  record, path = (source, "command") if isinstance(source, dict) else (read_json(source), str(source))
  if not isinstance(record, dict) or "commands" not in record:
    raise ValueError(f"{path}: commands: expected a JSON object with 'commands' ([T, width] rows), got "
                     f"{sorted(record) if isinstance(record, dict) else type(record).__name__}")
  unknown = sorted(set(record) - set(COMMAND_KEYS))
  if unknown:
    raise ValueError(f"{path}: keys: expected only {list(COMMAND_KEYS)}, got unknown {unknown}")
  try:
    options = dict(site=record.get("site", site), gripper=record.get("gripper", gripper),
                   rotation=bool(record.get("rotation", False)), closed_loop=bool(record.get("closed_loop", True)),
                   damping=float(record.get("damping", 0.05)), substeps=record.get("substeps"))
    spec = CommandSpec.create(model, record.get("mode", "joint"), fps=float(fps), **options)
    commands = np.asarray(record["commands"], np.float64)  # ragged or non-numeric rows raise here
    commands = check_commands(commands, spec, batched=commands.ndim == 3)
  except (TypeError, ValueError) as err:
    raise ValueError(f"{path}: {err}") from None
  commands = commands if commands.ndim == 3 else commands[None]
  if commands.shape[1] % frame_multiple:
    raise ValueError(f"{path}: commands: expected T rows with T a multiple of {frame_multiple} (the video has "
                     f"T + 1 = 1 + {frame_multiple} (K - 1) frames), got T = {commands.shape[1]}")
  return spec, commands.astype(np.float32)
