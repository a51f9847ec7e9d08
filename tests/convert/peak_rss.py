"""Peak host memory of one conversion or one load, in a fresh process (ru_maxrss only grows):

  python tests/convert/peak_rss.py convert SRC DST   # python -m hydra0_jax.convert --model auto
  python tests/convert/peak_rss.py load DIR          # convert.load_pretrained(DIR)

prints one JSON line: baseline_mib (after the imports and opening the source), peak_mib, model_mib
(the parameters in their dtype) and ratio = (peak - baseline) / model. The peak is VmHWM of
/proc/self/status, the high-water mark of this process image: `ru_maxrss` would not do, as Linux
carries it over exec from the forked parent (a pytest process with torch loaded reads 500 MB before
this script has done anything)."""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _mib() -> float:
  with open("/proc/self/status") as f:
    line = next(line for line in f if line.startswith("VmHWM:"))
  return int(line.split()[1]) / 1024  # kB


def main(argv) -> dict:
  import jax  # noqa: PLC0415, F401

  from hydra0_jax.convert import load_pretrained, pretrained  # noqa: PLC0415
  from hydra0_jax.convert.__main__ import main as convert  # noqa: PLC0415
  from hydra0_jax.convert.diffusers_wan import num_parameters  # noqa: PLC0415
  from hydra0_jax.models.dit import abstract_params  # noqa: PLC0415

  mode, *paths = argv
  if mode == "convert":
    source = pretrained.open_dit(paths[0])  # what the CLI reads first: configs, shard headers
    model_bytes = num_parameters(abstract_params(source.config)) * 4
    baseline = _mib()
    convert(["--from", paths[0], "--to", paths[1], "--model", "auto", "--quiet"])
  else:
    baseline = _mib()
    config, params = load_pretrained(paths[0])
    model_bytes = sum(x.nbytes for x in jax.tree.leaves(params))
  peak, model = _mib(), model_bytes / 2**20
  return {"mode": mode, "baseline_mib": baseline, "peak_mib": peak, "model_mib": model,
          "ratio": (peak - baseline) / model}


if __name__ == "__main__":
  print(json.dumps(main(sys.argv[1:])))
