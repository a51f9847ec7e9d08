"""notebooks/rollout.ipynb executed top to bottom in a real kernel (nbclient + ipykernel) against the trained
tiny run of tests/test_generate.py: no cell may fail, and the generated video must be embedded (an HTML5
<video> holding an MP4 that decodes to the command's 17 frames)."""

from __future__ import annotations

import base64
import os
import re

import nbformat
from nbclient import NotebookClient
from test_generate import NUM_STEPS, ROOT, trained_run  # noqa: F401 (the shared fixture)
from tiny_run import subprocess_env

from hydra0_jax.data import video_io

NOTEBOOK = os.path.join(ROOT, "notebooks", "rollout.ipynb")


def test_rollout_notebook_runs_and_shows_the_video(trained_run, tmp_path, monkeypatch):  # noqa: F811
  # The kernel inherits this environment: one CPU device, the run, and the compilation cache the README's
  # --command example test filled (same episode, scene, shapes and steps: the notebook's jit is a cache hit).
  for name, value in subprocess_env(trained_run["cache"]).items():
    monkeypatch.setenv(name, value)
  monkeypatch.delenv("XLA_FLAGS", raising=False)
  monkeypatch.setenv("HYDRA0_CHECKPOINT", trained_run["workdir"])
  monkeypatch.setenv("HYDRA0_NUM_STEPS", str(NUM_STEPS))
  monkeypatch.setenv("HYDRA0_EPISODE", f"{trained_run['root']}:ep000003")  # the README's example episode
  notebook = nbformat.read(NOTEBOOK, as_version=4)
  assert not any(cell.get("outputs") for cell in notebook.cells if cell.cell_type == "code")  # stored clean
  NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": ROOT}}).execute()
  outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
  assert not [o for o in outputs if o.output_type == "error"]
  text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
  assert re.search(r"first call \(trace \+ compile \+ run\) [\d.]+ s, second call [\d.]+ s, traces 1", text), text
  videos = [o.data["text/html"] for o in outputs if "text/html" in o.get("data", {})]
  assert len(videos) == 1 and "<video" in videos[0]
  payload = re.search(r'src="data:video/mp4;base64,([A-Za-z0-9+/=]+)"', videos[0])
  assert payload is not None
  path = tmp_path / "embedded.mp4"
  path.write_bytes(base64.b64decode(payload.group(1)))
  frames, _ = video_io.read_video(path)
  assert frames.shape[0] == 17 and frames.shape[2] == 2 * frames.shape[1]  # overlay | clean, side by side
  pngs = [o for o in outputs if "image/png" in o.get("data", {})]
  assert len(pngs) >= 3  # the first frame, the flow strip, the frame strip
