"""Where a run starts: the resume order of the trainer (architecture.md §4 "Checkpoints").

`resume_plan` (the first that applies wins):
  (a) "workdir": <workdir>/checkpoints holds a committed step -> continue from its latest step (a
      restarted or preempted job continues itself; `resume` and `pretrained` are then ignored);
  (b) "resume": `resume` names another run's checkpoint directory, a step directory inside it, or that
      run's workdir -> start from that step: params, optimizer state, EMA, step, key and data state;
  (b') "init": `init_from` names another run (as for `resume`) -> its trained parameters (its EMA when
      asked) and frozen base only; optimizer state, step, key and data start fresh (a new training
      stage, e.g. the causal conversion of the bidirectional model, paper §2.3); or a shipped weights
      folder (`is_weights_dir`, train/weights.py: `weights/<name>/`) -> its parameters, the same way;
  (c) "pretrained": `pretrained` names a directory `hydra0_jax.convert.load_pretrained` reads (diffusers,
      official Wan, or converted by `python -m hydra0_jax.convert`) or a frozen/ directory
      (`restore_frozen`) -> the backbone from it, the trainable part fresh;
  (d) "scratch": random initialisation.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

from hydra0_jax.checkpoint import (CONVERTED, FINGERPRINT, FROZEN, WEIGHTS_INDEX, Checkpointer, checkpoint_dir,
                                   frozen_dir, is_weights_dir)
from hydra0_jax.files import fail


class ResumePlan(NamedTuple):
  """source: "workdir" | "resume" | "init" | "pretrained" | "scratch"; path: the checkpoint directory (restore
  `step` from it with `Checkpointer`), the pretrained directory, or None; step: int or None."""
  source: str
  path: str | None
  step: int | None

  @property
  def format(self) -> str | None:
    """"orbax" (a Checkpointer directory), "weights" (a shipped weights folder, `init_from` only),
    "diffusers" (any directory `convert.load_pretrained` reads: diffusers, official Wan, converted),
    "frozen" or None (scratch)."""
    if self.source == "init" and is_weights_dir(self.path):
      return "weights"
    if self.source == "pretrained":
      return "frozen" if os.path.isfile(os.path.join(self.path, FINGERPRINT)) else "diffusers"
    return None if self.source == "scratch" else "orbax"

  @property
  def frozen(self) -> str | None:
    """The frozen base that goes with this start: the checkpoint run's frozen/ (if it has one) or the
    pretrained frozen directory; None otherwise."""
    if self.format == "frozen":
      return self.path
    if self.format == "orbax":
      candidate = os.path.join(os.path.dirname(self.path), FROZEN)
      return candidate if os.path.isfile(os.path.join(candidate, FINGERPRINT)) else None
    return None


def _committed_steps(directory: str) -> list[int]:
  if not os.path.isdir(directory):
    return []
  with Checkpointer(directory, read_only=True) as reader:
    return reader.all_steps()


def _resolve_resume(resume: str, field: str = "resume") -> ResumePlan:
  if is_weights_dir(resume):  # parameters only: no optimizer state, step or data position to resume
    fail(field, resume, "a checkpoint directory with a committed step, a step directory inside one, or a run's "
         "workdir (a shipped weights folder holds parameters only: start from it with init_from)",
         "a weights folder")
  for candidate in (resume, checkpoint_dir(resume)):
    steps = _committed_steps(candidate)
    if steps:
      return ResumePlan("resume", candidate, steps[-1])
  parent, name = os.path.split(resume.rstrip(os.sep))
  if name.isdigit():
    steps = _committed_steps(parent)
    if int(name) in steps:
      return ResumePlan("resume", parent, int(name))
    if steps:
      fail(parent, "step", f"one of the committed steps {steps}", int(name))
  fail(field, resume, "a checkpoint directory with a committed step, a step directory inside one, "
       "or a run's workdir", "none of these" if os.path.exists(resume) else "no such path")


def _resolve_pretrained(pretrained: str) -> ResumePlan:
  if is_weights_dir(pretrained):  # its config.json is the run's, not a diffusers one
    fail("pretrained", pretrained, "a diffusers, official Wan, converted or frozen/ directory (a shipped weights "
         "folder holds a whole trained world model: start from it with init_from)", "a weights folder")
  for name in ("config.json", "model_index.json", CONVERTED, FINGERPRINT):
    if os.path.isfile(os.path.join(pretrained, name)):
      return ResumePlan("pretrained", pretrained, None)
  if os.path.isfile(os.path.join(frozen_dir(pretrained), FINGERPRINT)):
    return ResumePlan("pretrained", frozen_dir(pretrained), None)
  fail("pretrained", pretrained, "a diffusers or official Wan directory (config.json or model_index.json; "
       f"for two experts, one expert's folder), a converted one ({CONVERTED}) or a frozen/ directory "
       f"({FINGERPRINT})", "none of these" if os.path.exists(pretrained) else "no such path")


def resume_plan(workdir, *, resume=None, pretrained=None, init_from=None) -> ResumePlan:
  """Where a run starts, in this order (the first that applies wins):
  (a) `<workdir>/checkpoints` holds a committed step -> ("workdir", that directory, latest step);
  (b) `resume` (another run's checkpoint directory, a step directory inside it, or its workdir) ->
      ("resume", its checkpoint directory, that step or its latest): params, optimizer, step, data;
  (b') `init_from` (the same kinds of path) -> ("init", its checkpoint directory, step): that run's
      trained parameters (and frozen base) only; optimizer, step, key and data start fresh (a new
      stage from a trained model: the causal conversion of §2.3 from the bidirectional run); or a
      shipped weights folder -> ("init", the folder, the step it was exported at), format "weights";
  (c) `pretrained` (a diffusers, official or converted directory, a frozen/ directory, or a workdir
      holding frozen/) ->
      ("pretrained", the directory, None): initialise the backbone from it;
  (d) ("scratch", None, None).
  A `resume` or `pretrained` that is consulted but holds nothing usable raises, naming the path;
  temporary (uncommitted) step directories never count."""
  own = checkpoint_dir(os.path.abspath(os.fspath(workdir)))
  steps = _committed_steps(own)
  if steps:
    return ResumePlan("workdir", own, steps[-1])
  if resume is not None:
    return _resolve_resume(os.path.abspath(os.fspath(resume)))
  if init_from is not None:
    init_from = os.path.abspath(os.fspath(init_from))
    if is_weights_dir(init_from):
      with open(os.path.join(init_from, WEIGHTS_INDEX)) as handle:
        step = json.load(handle).get("step")
      return ResumePlan("init", init_from, step if isinstance(step, int) else None)
    plan = _resolve_resume(init_from, field="init_from")
    return ResumePlan("init", plan.path, plan.step)
  if pretrained is not None:
    return _resolve_pretrained(os.path.abspath(os.fspath(pretrained)))
  return ResumePlan("scratch", None, None)
