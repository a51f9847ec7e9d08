"""A trained run, loaded for sampling (`load_run`), and its forward prediction of a recorded window.

The forward-mode generator (`python -m hydra0_jax.generate`, paper §2.2 "predict what a candidate command
will do") and the rollout notebook start here. A run's workdir (checkpoint.py's layout) holds everything:

  1. the run's config, stored as JSON under "config" in every checkpoint's metadata (train/loop.py). It
     is merged into `config.base_config()`, so keys added to the code after the run keep their defaults;
  2. `loop.build_job` (codec, world model, text encoder, optimizer) on a mesh of this host's devices (the
     stored mesh when it fits them, else every local device on the data axis: the parameters of the
     "dp" preset are replicated, other presets keep their sharded axes where they fit);
  3. the abstract train state with shardings (`loop._abstract`, architecture.md §4: no memory), restored straight
     into them; the frozen base from `<workdir>/frozen` when the run has one, checked against the
     fingerprint the checkpoint recorded;
  4. `step.eval_params`: the EMA weights when the run kept them (and `use_ema`), else the live ones.

A shipped weights folder (`weights/<name>/`, train/weights.py) loads the same way: its config.json for
1., its safetensors (cast back to the model's dtypes) for 3. and 4. (they hold what the export chose:
the EMA weights when the run kept them), the step it was exported at.

Single host: every array lives on this host's devices. Errors name the workdir and what is missing.

`forward_episode(loaded, EpisodeSpec(root, episode, camera, window), ...)` predicts one indexed window
(data/windows.py) from its first frame, caption and the robot's own action flow (flow mode "embodiment":
what a command determines at deployment, paper §2.1) or the recorded native actions, through the
training pipeline's own decoding (data/pipeline.py) and `rollout.rollout`; PSNR / SSIM over frames 1..
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from hydra0_jax import checkpoint, parallel
from hydra0_jax import frozen as frozen_lib
from hydra0_jax import rollout as rollout_lib
from hydra0_jax.data import pipeline, windows
from hydra0_jax.eval import metrics
from hydra0_jax.files import is_int
from hydra0_jax.flow import sampling
from hydra0_jax.models import world
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import loop
from hydra0_jax.train import step as step_lib
from hydra0_jax.train import weights

DEFAULT_TRACKS = sampling.DEFAULT_PART_RANGE[1]  # the most embodiment tracks a training sample draws


@dataclasses.dataclass
class Loaded:
  """job: `loop.Job` (mesh, codec, model, text encoder); params: the full parameters (trainable +
  frozen) for `rollout`; step: the restored step; config: the run's locked ConfigDict."""
  job: loop.Job
  params: nnx.State
  step: int
  config: ml_collections.ConfigDict


def _merge(target: ml_collections.ConfigDict, stored: dict, prefix: str, where: str) -> None:
  for key, value in stored.items():
    name = f"{prefix}{key}"
    if key in target and isinstance(target[key], ml_collections.ConfigDict):
      if not isinstance(value, dict):
        raise ValueError(f"{where}: metadata config.{name}: expected a section (JSON object), got {value!r}")
      _merge(target[key], value, f"{name}.", where)
      continue
    try:
      target[key] = value  # lists become the tuples of the defaults; unknown (retired) keys are kept
    except (TypeError, ValueError) as err:
      raise ValueError(f"{where}: metadata config.{name}: expected the type of the default "
                       f"{target[key]!r}, got {value!r} ({err})") from None


def run_config(stored: dict, *, where: str = "config") -> ml_collections.ConfigDict:
  """`base_config()` updated with a stored (JSON) config, locked; `where` prefixes the errors."""
  if not isinstance(stored, dict):
    raise ValueError(f"{where}: metadata config: expected a JSON object, got {type(stored).__name__}")
  c = config_lib.base_config()
  _merge(c, stored, "", where)
  return c.lock()


def checkpoint_steps(workdir) -> list[int]:
  """Committed steps of a run's workdir (ascending); ValueError naming it when there are none."""
  workdir = os.path.abspath(os.fspath(workdir))
  if not os.path.isdir(workdir):
    raise ValueError(f"{workdir}: workdir: expected a training run's directory, got no such directory")
  directory = checkpoint.checkpoint_dir(workdir)
  if not os.path.isdir(directory):
    raise ValueError(f"{workdir}: checkpoints: expected {checkpoint.CHECKPOINTS}/ with a committed step "
                     f"(python -m hydra0_jax.train writes it), got no such directory")
  with checkpoint.Checkpointer(directory, read_only=True) as reader:
    steps = reader.all_steps()
  if not steps:
    raise ValueError(f"{workdir}: checkpoints: expected a committed step in {directory}, got none")
  return steps


def read_metadata(workdir, step: int) -> dict:
  """The metadata item of one checkpoint step (config, model, frozen fingerprint, ...)."""
  directory = checkpoint.checkpoint_dir(os.path.abspath(os.fspath(workdir)))
  if not os.path.isdir(os.path.join(directory, str(step), "metadata")):
    raise ValueError(f"{workdir}: checkpoint step {step}: expected a metadata item holding the run's config "
                     f"(written by python -m hydra0_jax.train), got none")
  options = ocp.CheckpointManagerOptions(read_only=True, create=False, cleanup_tmp_directories=False,
                                         max_to_keep=None, save_interval_steps=0)
  with ocp.CheckpointManager(directory, options=options) as manager:
    restored = manager.restore(step, args=ocp.args.Composite(metadata=ocp.args.JsonRestore()))
  metadata = restored["metadata"]
  if not isinstance(metadata, dict) or not isinstance(metadata.get("config"), dict):
    raise ValueError(f"{workdir}: checkpoint step {step} metadata: expected a 'config' object, got keys "
                     f"{sorted(metadata) if isinstance(metadata, dict) else type(metadata).__name__}")
  return metadata


def _local_mesh(c: ml_collections.ConfigDict, devices: int | None) -> ml_collections.ConfigDict:
  """The config with a mesh that fits this host: the stored one if it does, else all devices on data."""
  local = jax.local_devices()
  count = len(local) if devices is None else int(devices)
  if isinstance(devices, bool) or not 1 <= count <= len(local):
    raise ValueError(f"devices: expected None or an integer in [1, {len(local)}] (local devices), got {devices!r}")
  stored = {a: int(c.mesh[a]) for a in parallel.MESH_AXES}
  try:
    mesh = parallel.make_mesh(stored, local[:count])
    shape = dict(mesh.shape)
    if devices is not None and mesh.size != count:
      raise ValueError("uses fewer devices than asked")
  except ValueError as err:
    shape = {**{a: 1 for a in parallel.MESH_AXES}, "data": count}
    warnings.warn(f"{c.workdir}: mesh {stored} of the run does not fit {count} local device(s) ({err}): "
                  f"sampling data-parallel on {count}", stacklevel=3)
  c = c.unlock()
  for axis in parallel.MESH_AXES:
    c.mesh[axis] = int(shape[axis])
  return c.lock()


def _load_weights(path: str, *, step: int | None, use_ema: bool, devices: int | None) -> Loaded:
  """`load_run` of a shipped weights folder: its step only; the exported weights (no live ones beside
  an exported EMA)."""
  index = weights.read_index(path)
  if step is not None and (isinstance(step, bool) or step != index["step"]):
    raise ValueError(f"{path}: step: expected None or the step the weights were exported at ({index['step']}), "
                     f"got {step!r}")
  if not use_ema and index["ema"]:
    raise ValueError(f"{path}: use_ema: the folder holds the run's EMA weights only (exported without --no-ema); "
                     "expected use_ema=True, got False")
  c = _local_mesh(weights.read_config(path), devices)
  with c.unlocked():
    c.workdir = path
  job = loop.build_job(c)
  abstract_state, abstract_frozen = loop._abstract(job)
  (params,) = weights.fill(path, step_lib.merge_params(abstract_state["params"], abstract_frozen))
  return Loaded(job=job, params=params, step=int(index["step"]), config=c)


def load_run(workdir, *, step: int | None = None, use_ema: bool = True, devices: int | None = None,
             other_expert: str | None = None) -> Loaded:
  """Loads a training run for sampling (module docstring): the latest step (or `step`), the EMA weights
  when kept and `use_ema`, on the first `devices` local devices (None: all of them). `workdir` may be a
  shipped weights folder (`checkpoint.is_weights_dir`).

  A run that tuned one expert of two (Wan2.2-A14B, `model.expert`) samples with both when the other one is
  found (`with_other_expert`): in `other_expert` (a two-expert checkpoint or that expert's own directory), else
  in the run's `model.pretrained` when that holds both; without it the run's expert denoises every step, with a
  warning."""
  workdir = os.path.abspath(os.fspath(workdir))
  loaded = _load(workdir, step=step, use_ema=use_ema, devices=devices)
  model = loaded.job.model
  if model.expert is None:
    if other_expert is not None:
      raise ValueError(f"{workdir}: other_expert: the run is not one expert of two (model.expert is unset), got "
                       f"{other_expert!r}")
    return loaded
  source = other_expert or _two_expert_pretrained(loaded.config)
  if source is None:
    warnings.warn(f"{workdir}: the run tuned expert {model.expert!r} of {model.backbone.experts} and no other expert "
                  f"was given (other_expert / --other-expert) or found in model.pretrained: it denoises every "
                  f"step alone", stacklevel=2)
    return loaded
  return with_other_expert(loaded, source)


def _two_expert_pretrained(c: ml_collections.ConfigDict) -> str | None:
  """The run's model.pretrained when it is a checkpoint of both experts that is still there."""
  from hydra0_jax.convert.pretrained import expert_names  # noqa: PLC0415

  path = str(c.model.get("pretrained", "") or "")
  if not path or not os.path.isdir(path):
    return None
  try:
    return path if expert_names(path) else None
  except (OSError, ValueError):
    return None


def with_other_expert(loaded: Loaded, path: str) -> Loaded:
  """The sampling model of both experts (`WorldModel.expert = None`, rollout.py routes each step) from a run
  that tuned one of them: that expert as trained, the other from the pretrained checkpoint `path` with its
  LoRA at zero and its adapters at their initial values (the pretrained expert itself: paper appendix "Wan2.2
  Implementation" tunes the high-noise expert only), placed with the trained expert's shardings."""
  model = loaded.job.model
  other = next(e for e in model.backbone.experts if e != model.expert)
  other_model = model.expert_model(other)
  backbone = loop.load_backbone(other_model, path)
  params = jax.jit(lambda b: world.init_params(other_model, jax.random.key(0), b))(backbone)
  flat_trained = dict(nnx.to_flat_state(loaded.params))
  flat_other = list(nnx.to_flat_state(params))
  if set(flat_trained) != {p for p, _ in flat_other}:
    raise ValueError(f"{path}: expert {other!r}: expected the parameter paths of the run's expert {model.expert!r}, got "
                     f"{sorted({p for p, _ in flat_other} ^ set(flat_trained))[:4]} differing")
  placed = []
  for names, var in flat_other:
    ref = flat_trained[names].get_value()
    placed.append((names, var.replace(jax.device_put(var.get_value().astype(ref.dtype), ref.sharding))))
  both = dataclasses.replace(model, expert=None)
  job = dataclasses.replace(loaded.job, model=both)
  return Loaded(job=job, params=nnx.State({model.expert: loaded.params, other: nnx.from_flat_state(placed)}),
                step=loaded.step, config=loaded.config)


def _load(workdir: str, *, step: int | None, use_ema: bool, devices: int | None) -> Loaded:
  if checkpoint.is_weights_dir(workdir):
    return _load_weights(workdir, step=step, use_ema=use_ema, devices=devices)
  steps = checkpoint_steps(workdir)
  if step is None:
    step = steps[-1]
  elif not is_int(step) or step not in steps:
    raise ValueError(f"{workdir}: step: expected one of the committed steps {steps}, got {step!r}")
  metadata = read_metadata(workdir, step)
  c = run_config(metadata["config"], where=f"{workdir}: checkpoint step {step}")
  c = _local_mesh(c, devices)
  with c.unlocked():
    c.workdir = workdir  # where it is now (the run may have been moved)
  job = loop.build_job(c)
  abstract_state, abstract_frozen = loop._abstract(job)
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(workdir), read_only=True) as reader:
    restored = reader.restore(abstract_state, step)
  frozen = abstract_frozen  # an empty state when the run trained everything
  if jax.tree.leaves(abstract_frozen):
    directory = checkpoint.frozen_dir(workdir)
    if not os.path.isfile(os.path.join(directory, checkpoint.FINGERPRINT)):
      raise ValueError(f"{workdir}: frozen: expected the run's frozen base in {directory} (the model has "
                       f"frozen parameters), got no such checkpoint")
    frozen = frozen_lib.restore_frozen(directory, abstract_frozen, expect=metadata.get("frozen_fingerprint"))
  params = step_lib.eval_params(restored.state, frozen, use_ema=bool(use_ema))
  return Loaded(job=job, params=params, step=int(restored.step), config=c)


# ----------------------------------------------------------------------------------- recorded windows


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
  root: str
  episode_id: str
  camera: str | None = None
  window: int | None = None


def parse_episode_spec(text: str) -> EpisodeSpec:
  """ROOT:EPISODE_ID[:CAMERA[:WINDOW]] -> EpisodeSpec."""
  parts = str(text).split(":")
  if not 2 <= len(parts) <= 4 or not all(parts):
    raise ValueError(f"--episode: expected ROOT:EPISODE_ID[:CAMERA[:WINDOW]] with no empty part, got {text!r}")
  if len(parts) == 4 and not parts[3].isdigit():
    raise ValueError(f"--episode: WINDOW: expected a window index >= 0, got {parts[3]!r} in {text!r}")
  return EpisodeSpec(parts[0], parts[1], parts[2] if len(parts) > 2 else None,
                     int(parts[3]) if len(parts) == 4 else None)


def find_window(spec: EpisodeSpec) -> tuple[int, dict]:
  """(index line, window record) of the spec (camera and window default to the episode's first)."""
  records = windows.read_index(spec.root)
  mine = [(line, r) for line, r in enumerate(records) if r["episode_id"] == spec.episode_id]
  if not mine:
    ids = sorted({r["episode_id"] for r in records})
    raise ValueError(f"{spec.root}: episode: expected one of the indexed episodes {ids[:6]}"
                     f"{' ...' if len(ids) > 6 else ''}, got {spec.episode_id!r}")
  camera = spec.camera or mine[0][1]["camera"]
  on_camera = [(line, r) for line, r in mine if r["camera"] == camera]
  if not on_camera:
    raise ValueError(f"{spec.root}: episode {spec.episode_id!r} camera: expected one of "
                     f"{sorted({r['camera'] for _, r in mine})}, got {camera!r}")
  window = 0 if spec.window is None else spec.window
  for line, record in on_camera:
    if record["window_index"] == window:
      return line, record
  raise ValueError(f"{spec.root}: episode {spec.episode_id!r} camera {camera!r} window: expected one of "
                   f"{[r['window_index'] for _, r in on_camera]}, got {window}")


def replicated(mesh, tree):
  """Inputs replicated over the run's mesh (the parameters carry their own shardings)."""
  return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def episode_batch(loaded: Loaded, spec: EpisodeSpec, *, num_tracks: int = DEFAULT_TRACKS) -> tuple[dict, dict]:
  """(collated batch of one window with its video and the robot's flow, window record); the pipeline's
  own decoding, resolution fit and (native-action model) actions, flow mode "embodiment" with
  min(num_tracks, visible robot tracks) tracks."""
  c, job = loaded.config, loaded.job
  if not is_int(num_tracks) or not 1 <= num_tracks <= int(c.data.max_tracks):
    raise ValueError(f"num_tracks: expected an integer in [1, data.max_tracks = {c.data.max_tracks}], got "
                     f"{num_tracks!r}")
  line, record = find_window(spec)
  pcfg = config_lib.make_pipeline_config(c, job.codec, job.model, batch_size=1, shuffle=False)
  pcfg = dataclasses.replace(pcfg, codec=None, include_video=True, sampling=sampling.single_mode(
      "embodiment", num_tracks))
  dataset = pipeline.DatasetSpec(root=spec.root, split=None, keep_only=False)
  name = os.path.basename(os.path.normpath(spec.root))
  sample = pipeline.load_sample(dataset, name, 0, line, record, 0, pcfg)
  return pipeline.collate([sample], pcfg), record


def forward_episode(loaded: Loaded, spec: EpisodeSpec, *, settings: rollout_lib.SampleSettings, key,
                    num_tracks: int = DEFAULT_TRACKS) -> dict:
  """The recorded window's prediction: {"generated", "ground_truth" uint8 [T, H, W, 3], "tracks",
  "visible", "category", "caption", "record", "psnr", "ssim"} (metrics over frames 1..)."""
  batch, record = episode_batch(loaded, spec, num_tracks=num_tracks)
  job = loaded.job
  inputs = dict(first_frame=batch["video"][:, 0], tracks_px=batch["tracks"], visible=batch["visible"],
                context=job.text_encoder.encode([str(s) for s in batch["caption"]]), actions=batch.get("actions"))
  inputs = replicated(job.mesh, {k: v for k, v in inputs.items() if v is not None})
  video = rollout_lib.make_rollout(job.model, job.codec, settings)(loaded.params, key=key, **inputs)
  generated = np.asarray(jax.device_get(rollout_lib.to_uint8(video)))
  gt = np.asarray(batch["video"], np.uint8)
  return dict(generated=generated[0], ground_truth=gt[0], tracks=batch["tracks"][0], visible=batch["visible"][0],
              category=batch["category"][0], caption=str(batch["caption"][0]), record=record,
              psnr=float(metrics.psnr(generated[:, 1:], gt[:, 1:], data_range=255.0).mean[0]),
              ssim=float(metrics.ssim(generated[:, 1:], gt[:, 1:], data_range=255.0).mean[0]))
