"""`python -m hydra0_jax.train --config configs/NAME.py [--config.key=value ...]`.

The config file's `get_config()` returns a locked `ml_collections.ConfigDict` (start from
`hydra0_jax.train.config.base_config()`); `--config.section.key=value` overrides any key and a misspelt
key is an error. The run writes into `config.workdir` and resumes there when restarted (loop.py). Relative
paths of the config (`PATH_KEYS`, `data.roots`) are taken against the directory the command runs in and
stored absolute, so `generate`, `eval` and a resume started elsewhere find the same files.
`--abstract N` prints the memory plan of the config on N devices instead (train/plan.py).
"""

from __future__ import annotations

import json
import os
import sys


# The config's file paths; "" (unset) stays "".
PATH_KEYS = ("workdir", "resume", "init_from", "model.pretrained", "model.codec_path", "model.text_embeddings",
             "model.text_encoder_path", "model.text_tokenizer")


def absolute_paths(c):
  """`c` with the paths of PATH_KEYS and data.roots made absolute against the current directory (in place:
  a locked ConfigDict still takes new values of its own keys); returns it."""
  for key in PATH_KEYS:
    node, name = c, key
    if "." in key:
      section, name = key.split(".")
      node = c[section]
    if name in node and isinstance(node[name], str) and node[name]:
      node[name] = os.path.abspath(node[name])
  c.data.roots = tuple(os.path.abspath(root) for root in c.data.roots)
  return c


def main(argv=None) -> int:
  os.environ.setdefault("MUJOCO_GL", "egl")
  os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
  from absl import flags
  from ml_collections import config_flags

  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "experiment config file (configs/NAME.py)",
                                  flag_values=flag_values, lock_config=True)
  flags.DEFINE_integer("abstract", 0, "build the train state abstractly on this many devices and print the "
                       "memory per device (train/plan.py); nothing is trained", flag_values=flag_values)
  args = sys.argv if argv is None else [sys.argv[0]] + list(argv)
  try:
    flag_values(args)
  except flags.Error as err:
    print(f"python -m hydra0_jax.train: {err}", file=sys.stderr)
    return 2
  if flag_values.config is None:
    print("python -m hydra0_jax.train: --config: expected a config file such as configs/demo.py", file=sys.stderr)
    return 2
  config = absolute_paths(flag_values.config)
  if flag_values.abstract:
    from hydra0_jax.train import plan  # noqa: PLC0415

    print(json.dumps(plan.memory_report(config, flag_values.abstract), indent=1))
    return 0
  from hydra0_jax.train import loop  # noqa: PLC0415 (after flags: fast --help and errors)

  summary = loop.run(config)
  import jax  # noqa: PLC0415

  if jax.process_index() == 0:
    print(json.dumps({k: summary[k] for k in ("workdir", "steps", "wall_s", "checkpoints", "samples", "metrics")},
                     indent=1))
    headline = {k: v for k, v in summary["eval"].items() if not isinstance(v, list)}  # per window: summary.json
    print("eval: " + json.dumps(headline, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
