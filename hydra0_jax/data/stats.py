"""Dataset statistics in the shape of the paper's Table 1 (§3 "Datasets", "Multi-Embodiment Training
Corpus"): per dataset and embodiment, episodes, windows before filtering, windows each filter drops,
windows after filtering, hours and license.

`python -m hydra0_jax.data.stats DIR [DIR ...]` prints the table; each DIR is a dataset root (with a
manifest.json) or a folder of dataset roots. The window index must exist (windows.build_index), or
pass `--build` to build it with the given window / fps / size first. As in Table 1, "hours" counts
the kept windows (windows x window length / fps); "video h" is all stored video, every camera stream.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

from hydra0_jax.data import layout, windows

COLUMNS = ("dataset", "embodiment", "episodes", "windows before", "static", "frozen gripper", "caption",
           "windows after", "hours", "video h", "license")


def dataset_rows(root, index: str = windows.INDEX) -> list[dict]:
  """One row per embodiment of the dataset at `root` (embodiments without episodes are left out).
  A filter column counts the windows that filter fails when it is enabled, else None; a window
  failing two filters counts in both, so the columns need not add up to before - after."""
  manifest = layout.read_manifest(root)
  records = windows.read_index(root, index)
  rows: dict[str, dict] = {}

  def row(embodiment: str) -> dict:
    if embodiment not in rows:
      rows[embodiment] = dict(dataset=manifest.name, embodiment=manifest.embodiments.get(embodiment, embodiment),
                              embodiment_id=embodiment, episodes=0, windows_before=0, windows_after=0,
                              dropped={name: None for name in windows.FILTERS}, hours=0.0, video_hours=0.0,
                              license=manifest.license)
    return rows[embodiment]

  for episode_id in layout.list_episodes(root):
    info = layout.read_episode_info(root, episode_id)
    entry = row(info["embodiment_id"])
    entry["episodes"] += 1
    entry["video_hours"] += len(info["cameras"]) * info["num_frames"] / info["fps"] / 3600.0
  for record in records:
    entry = row(record["embodiment_id"])
    entry["windows_before"] += 1
    entry["windows_after"] += int(record["keep"])
    if record["keep"]:
      entry["hours"] += record["length"] / record["fps"] / 3600.0
    for name, verdict in record["filters"].items():
      if verdict["enabled"]:
        entry["dropped"][name] = (entry["dropped"][name] or 0) + int(not verdict["passed"])
  return [rows[key] for key in sorted(rows)]


def total_row(rows: Sequence[dict]) -> dict:
  dropped = {}
  for name in windows.FILTERS:
    counts = [r["dropped"][name] for r in rows if r["dropped"][name] is not None]
    dropped[name] = sum(counts) if counts else None
  return dict(dataset="Total", embodiment="", embodiment_id="", license="", dropped=dropped,
              **{key: sum(r[key] for r in rows) for key in ("episodes", "windows_before", "windows_after",
                                                            "hours", "video_hours")})


def format_table(rows: Sequence[dict]) -> str:
  """A plain-text table with thousands separators, one line per row and a Total line."""
  def cells(r):
    count = lambda v: "-" if v is None else f"{v:,}"  # noqa: E731
    hours = lambda h: f"{h:,.1f}" if h >= 1 or h == 0 else f"{h:.3g}"  # noqa: E731  (test corpora are tiny)
    return [r["dataset"], r["embodiment"], count(r["episodes"]), count(r["windows_before"]),
            count(r["dropped"]["static"]), count(r["dropped"]["frozen_gripper"]), count(r["dropped"]["caption"]),
            count(r["windows_after"]), hours(r["hours"]), hours(r["video_hours"]), r["license"]]

  table = [list(COLUMNS)] + [cells(r) for r in rows] + [cells(total_row(rows))]
  widths = [max(len(line[i]) for line in table) for i in range(len(COLUMNS))]
  text = []
  for k, line in enumerate(table):
    # Text columns (dataset, embodiment, license) align left, numbers right.
    text.append("  ".join(c.ljust(w) if i in (0, 1, 10) else c.rjust(w)
                          for i, (c, w) in enumerate(zip(line, widths))))
    if k == 0 or k == len(table) - 2:
      text.append("  ".join("-" * w for w in widths))
  return "\n".join(line.rstrip() for line in text)


def dataset_roots(path) -> list[str]:
  path = os.fspath(path)
  if os.path.isfile(os.path.join(path, "manifest.json")):
    return [path]
  found = sorted(os.path.join(path, name) for name in os.listdir(path) if not name.startswith(".")
                 and os.path.isfile(os.path.join(path, name, "manifest.json"))) if os.path.isdir(path) else []
  if not found:
    raise ValueError(f"{path}: expected a dataset root (manifest.json) or a folder of dataset roots, got neither")
  return found


def main(argv: Sequence[str] | None = None) -> str:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.data.stats", description=__doc__.split("\n\n")[0])
  parser.add_argument("dirs", nargs="+", help="dataset roots, or folders of dataset roots")
  parser.add_argument("--build", action="store_true", help="(re)build each window index first")
  parser.add_argument("--window", type=int, default=81)
  parser.add_argument("--fps", type=float, default=16.0)
  parser.add_argument("--short-side", type=int, default=None, help="resample to this short side (default: keep)")
  parser.add_argument("--index", default=windows.INDEX, help="window index name (ROOT/NAME.jsonl)")
  parser.add_argument("--static-tracks", choices=windows.STATIC_TRACKS, default="all",
                      help="the static filter over all tracks (paper) or the foreground (fixed cameras)")
  args = parser.parse_args(argv)
  rows = []
  for path in args.dirs:
    for root in dataset_roots(path):
      if args.build:
        windows.build_index(root, window=args.window, fps=args.fps, size=args.short_side, index=args.index,
                            static_tracks=args.static_tracks)
      rows.extend(dataset_rows(root, args.index))
  table = format_table(rows)
  print(table)
  return table


if __name__ == "__main__":
  try:
    main(sys.argv[1:])
  except ValueError as err:
    raise SystemExit(f"stats: {err}") from None
