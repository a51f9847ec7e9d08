"""The evaluation page (`index.html` beside `report.md`, eval/runner.py): a static page a researcher opens to
look at results, with no server and nothing fetched from the network.

- the paper-style table per split (eval/report.py's cells: mean ± standard error over windows; the best
  evaluation of a column in bold, the references below the evaluations);
- the training curves (eval/plots.py PNGs);
- per split, the video panels (action flow | generated | ground truth) of every evaluation, one row per
  window and one column per evaluation, so that checkpoints play side by side; "play row" starts a row's
  videos together from frame 0.

Paths are relative to the page, so the folder can be copied or served as it is. A small script counts the
videos that loaded and the ones that failed into `<body data-videos-loaded data-videos-failed>` (what the
headless-browser test reads).
"""

from __future__ import annotations

import html
import os

from hydra0_jax.files import write_text
from hydra0_jax.eval import report

STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.reference td { color: #666; font-style: italic; }
.figures img { width: 420px; margin: 0 1em 1em 0; }
.videos td { vertical-align: top; text-align: center; }
video { width: 320px; display: block; image-rendering: pixelated; }
"""

SCRIPT = """
(function () {
  const videos = Array.from(document.querySelectorAll("video"));
  let loaded = 0, failed = 0;
  const mark = () => {
    document.body.dataset.videosLoaded = loaded;
    document.body.dataset.videosFailed = failed;
  };
  videos.forEach((v) => {
    if (v.readyState >= 2) { loaded += 1; return; }
    v.addEventListener("loadeddata", () => { loaded += 1; mark(); }, { once: true });
    v.addEventListener("error", () => { failed += 1; mark(); }, { once: true });
    const source = v.querySelector("source");
    if (source) source.addEventListener("error", () => { failed += 1; mark(); }, { once: true });
  });
  mark();
  document.querySelectorAll("button.play-row").forEach((b) => b.addEventListener("click", () => {
    b.closest("tr").querySelectorAll("video").forEach((v) => { v.currentTime = 0; v.play(); });
  }));
})();
"""


def _best(rows, key: str, evaluations: int, higher: bool) -> str | None:
  values = [(r[1][key]["mean"], r[0]) for r in rows[:evaluations] if r[1].get(key) is not None]
  if len(values) < 2:
    return None
  return (max if higher else min)(values)[1]


def table_html(split: str, t: dict, evaluations: int) -> str:
  """One split's table; the first `evaluations` rows are evaluations, the rest references."""
  columns = [(h, k, b) for h, k, b in report.COLUMNS if any(r[1].get(k) is not None for r in t["rows"])]
  title = report.SPLIT_NAMES.get(split, split) + (f", {t['windows']} windows" if t["windows"] else "")
  head = "".join(f"<th>{html.escape(h)}</th>" for h, _, _ in columns)
  body = []
  best = {k: _best(t["rows"], k, evaluations, b == "higher") for _, k, b in columns}
  for i, (label, row) in enumerate(t["rows"]):
    cells = []
    for _, key, _ in columns:
      text = html.escape(report.format_cell(row.get(key), key))
      cells.append(f"<td><b>{text}</b></td>" if i < evaluations and best[key] == label else f"<td>{text}</td>")
    kind = "evaluation" if i < evaluations else "reference"
    body.append(f'<tr class="{kind}"><td>{html.escape(label)}</td>{"".join(cells)}</tr>')
  return (f"<h3>{html.escape(title)}</h3>\n<table class=\"metrics\" data-split=\"{split}\">"
          f"<tr><th></th>{head}</tr>\n" + "\n".join(body) + "</table>")


def videos_html(split: str, evaluations: list[tuple[str, dict]], folders: list[str]) -> str:
  """One split's panel grid: a row per window, a column per evaluation."""
  lists = [summary["eval"].get(f"{split}/videos", []) for _, summary in evaluations]
  count = max((len(v) for v in lists), default=0)
  if not count:
    return ""
  ids = next((s["eval"].get(f"{split}/window_ids") for _, s in evaluations if s["eval"].get(f"{split}/window_ids")), [])
  head = "".join(f"<th>{html.escape(name)}</th>" for name, _ in evaluations)
  rows = []
  for i in range(count):
    cells = []
    for videos, folder in zip(lists, folders):
      if i < len(videos):
        src = html.escape(f"{folder}/{videos[i]}", quote=True)
        cells.append(f'<td><video controls muted loop preload="auto" playsinline><source src="{src}" '
                     f'type="video/mp4"></video></td>')
      else:
        cells.append("<td>-</td>")
    label = html.escape(ids[i] if i < len(ids) else f"window {i}")
    rows.append(f'<tr><td>{label}<br><button class="play-row">play row</button></td>{"".join(cells)}</tr>')
  return (f"<h3>{html.escape(report.SPLIT_NAMES.get(split, split))}: panels (action flow, generated, ground truth)"
          f"</h3>\n<table class=\"videos\"><tr><th>window</th>{head}</tr>\n" + "\n".join(rows) + "</table>")


def write_page(path: str, tables: dict, figures: list[dict], evaluations: list[tuple[str, dict]],
               folders: list[str] | None = None) -> str:
  """Writes the page at `path` (atomically). tables: `report.table` of the evaluations; figures:
  `plots.training_curves`; evaluations: [(name, summary)]; folders: each evaluation's folder relative to the
  page (default: the names as eval/runner.py writes them)."""
  from hydra0_jax.eval import runner  # noqa: PLC0415 (runner imports this module)

  folders = folders or [runner.safe_name(name) for name, _ in evaluations]
  parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">', "<title>hydra0_jax evaluation</title>",
           f"<style>{STYLE}</style></head><body>", "<h1>Evaluation</h1>",
           "<p>Mean ± standard error over windows (EPE in pixels of the evaluated frames). Rows in italics are "
           "references: the first frame held still, every track kept at frame 0, the tracker on the ground truth."
           "</p>"]
  parts += [table_html(split, t, len(evaluations)) for split, t in tables.items()]
  if figures:
    parts.append("<h2>Training curves</h2><div class=\"figures\">")
    parts += [f'<img src="{html.escape(f["path"], quote=True)}" alt="{html.escape(f["title"], quote=True)}">'
              for f in figures]
    parts.append("</div>")
  grids = [videos_html(split, evaluations, folders) for split in tables]
  if any(grids):
    parts.append("<h2>Samples</h2>")
    parts += [g for g in grids if g]
  parts += [f"<script>{SCRIPT}</script>", "</body></html>", ""]
  text = "\n".join(parts)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  write_text(path, text)
  return text
