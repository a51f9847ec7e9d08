"""The state of an evaluation folder (eval/runner.py): its settings and the check on resume, the per-window
lines appended one batch at a time."""

from __future__ import annotations

import dataclasses
import json
import os

from hydra0_jax.files import fail, read_json, read_jsonl, write_json, write_text

SCHEMA = 1
WINDOWS_FILE = "windows.jsonl"
# Settings that may differ on resume: more windows extend the evaluation (window i is generated from the same
# batch and key whatever the total), the panel count and splits only choose what is written.
RESUMABLE = ("windows", "splits", "panels", "export_tracking", "name", "videos_from")
# What decides the generated videos: an evaluation may take them from another (`--videos-from`) that agrees.
GENERATION = ("run", "step", "num_steps", "batch", "seed", "use_ema", "still_detail_tau")


@dataclasses.dataclass(frozen=True)
class Settings:
  run: str
  step: int
  name: str
  splits: tuple[str, ...]
  windows: int
  batch: int
  num_steps: int
  seed: int
  use_ema: bool
  epe: bool
  tracker: str  # "lucas_kanade" or the folder of imported tracks
  lpips: str
  fvd: bool
  panels: int
  export_tracking: bool
  videos_from: str = ""  # an earlier evaluation folder whose exported videos stand in for generation
  still_detail_tau: float = 0.0  # the decoding's model.still_detail_tau (rollout.decode)

  def record(self) -> dict:
    return {"schema": SCHEMA, **dataclasses.asdict(self), "splits": list(self.splits)}


def parse_checkpoint(text: str) -> tuple[str, int | None]:
  """`RUN` or `RUN@STEP` -> (path, step or None)."""
  path, at, step = text.rpartition("@")
  if at and step.isdigit() and path:
    return path, int(step)
  return text, None


def check_settings(folder: str, settings: Settings) -> None:
  """Writes `settings.json`, or checks a resumed folder's against these (module docstring)."""
  path = os.path.join(folder, "settings.json")
  new = settings.record()
  if os.path.isfile(path):
    old = read_json(path)
    defaults = {f.name: f.default for f in dataclasses.fields(Settings) if f.default is not dataclasses.MISSING}
    for key, value in new.items():
      if key not in RESUMABLE and old.get(key, defaults.get(key)) != value:  # a key added later: its default
        fail(path, key, f"{old.get(key)!r} (the evaluation in this folder; use another --out to evaluate "
             f"with other settings)", repr(value))
  write_json(path, new)


def check_videos_from(folder: str, settings: Settings) -> None:
  """`--videos-from`: the folder's evaluation generated what this one would (GENERATION) and exported it."""
  path = os.path.join(folder, "settings.json")
  if not os.path.isfile(path):
    fail(folder, "settings.json", "an evaluation folder of eval/runner.py (--videos-from)", "no such file")
  old, new = read_json(path), settings.record()
  defaults = {f.name: f.default for f in dataclasses.fields(Settings) if f.default is not dataclasses.MISSING}
  for key in GENERATION:
    if old.get(key, defaults.get(key)) != new[key]:
      fail(path, key, f"{new[key]!r} (what this evaluation would generate)", repr(old.get(key)))
  if not old.get("export_tracking"):
    fail(path, "export_tracking", "true (its generated videos exported losslessly)", old.get("export_tracking"))


def read_windows(path: str) -> dict[tuple[str, str], dict]:
  """{(split, window_id): line} of a windows.jsonl. A torn last line (a kill mid-write) is cut off the file,
  so that the next append starts a line of its own; its batch is evaluated again."""
  records, torn = read_jsonl(path)
  if torn:
    write_text(path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in records))
  out = {}
  for i, record in enumerate(records):
    if not isinstance(record, dict) or not {"split", "window_id"} <= set(record):
      fail(path, f"record {i}", "a window's record with 'split' and 'window_id'", str(record)[:80])
    out[(record["split"], record["window_id"])] = record
  return out


def append_lines(path: str, records: list[dict]) -> None:
  """Appends one batch's lines in one write and fsyncs them (read_windows drops a torn tail)."""
  text = "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)
  with open(path, "a") as handle:
    handle.write(text)
    handle.flush()
    os.fsync(handle.fileno())


def safe_name(name: str) -> str:
  """An evaluation's folder name: its label with anything but letters, digits and -_.@ as _."""
  return "".join(ch if ch.isalnum() or ch in "-_.@" else "_" for ch in name)
