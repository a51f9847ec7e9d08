"""`run(config)`: the training job in phases (paper §2.2 training, architecture.md §4).

  1. mesh       distributed init (parallel.py), the device mesh and the logical-axis rules
  2. data       the corpus (generated if missing), window index, the grain mixture iterator
  3. model      the world model (backbone + adapter + LoRA), codec, text encoder, optimizer
  4. shardings  abstract state by `jax.eval_shape` -> shardings; parameters are created or restored
                straight into them
  5. step       `jax.jit(train_step)` with in/out shardings, the state donated
  6. restore    checkpoint.py's resume order: own workdir -> `resume` -> `init_from` (another run or a
                shipped weights folder) -> `model.pretrained` -> scratch; stage "wam" maps its `init_from` run onto
                the world action model (fresh LoRA and heads, train/wam.py `start_from`)
  7. loop       steps (their inputs moved onto the device a step or two ahead by a thread: data.device_prefetch),
                logs (progress bar, JSONL, TensorBoard), async checkpoints, periodic samples
  8. eval       samples + PSNR / SSIM / flow EPE on held-out windows and the held-out embodiment;
                `summary.json`

Each process feeds its own shard of the global batch (`global_batch_from_local`). A kill at any point
loses at most the steps since the last checkpoint: the iterator state is saved with it, so a restarted
run sees the same later batches and, the step being deterministic, the same losses.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import jax
import numpy as np

from hydra0_jax import checkpoint, parallel
from hydra0_jax import distributed as distributed_lib
from hydra0_jax import frozen as frozen_lib
from hydra0_jax import resume as resume_lib
from hydra0_jax.data import pipeline
from hydra0_jax.files import write_json
from hydra0_jax.models import world
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import data as data_lib
from hydra0_jax.train import evaluate, logs
from hydra0_jax.train import step as step_lib
from hydra0_jax.train import weights


class NonFiniteLoss(RuntimeError):
  """The loss or gradient norm of a step was NaN/inf (the state was left at the previous step)."""


@dataclasses.dataclass
class Job:
  """What the phases build; `evaluate` and the notebook reuse it."""
  config: object
  mesh: jax.sharding.Mesh
  rules: object
  codec: object
  model: world.WorldModel
  text_encoder: object
  tx: object
  optim: step_lib.OptimConfig
  state_shardings: object = None
  frozen_shardings: object = None
  critic_tx: object = None  # stage "dmd": the critic's optimizer (distill/dmd.py)


def _log0(*args):
  if jax.process_index() == 0:
    print(*args, flush=True)


def build_job(c, *, inputs: bool = True) -> Job:
  """Phases 1 and 3: mesh, model, optimizer (no data, no parameters yet); `inputs=False` leaves out the
  codec and text encoder (callers that feed latents and context, e.g. bench train_step)."""
  mesh_shape = {a: int(c.mesh[a]) for a in ("data", "fsdp", "tensor", "context")}
  mesh = parallel.make_mesh(mesh_shape)
  rules = parallel.resolve_rules(c.mesh.preset)
  codec = config_lib.make_codec(c) if inputs else None
  model = config_lib.make_world_model(c)
  optim = config_lib.make_optim(c)
  text_encoder = config_lib.make_text_encoder(c, model) if inputs else None
  critic_tx = step_lib.make_tx(config_lib.make_critic_optim(c)) if config_lib.stage(c) == "dmd" else None
  return Job(c, mesh, rules, codec, model, text_encoder, step_lib.make_tx(optim), optim, critic_tx=critic_tx)


def _distilling(job: Job) -> bool:
  return job.critic_tx is not None


def _wam(job: Job) -> bool:
  return job.model.heads is not None  # stage "wam" (train/wam.py)


def _flow_init_fn(job: Job):
  """key, backbone -> (flow-stage train state, frozen) (train/step.py)."""
  return step_lib.make_init(job.model, job.tx, ema=job.optim.ema_decay is not None,
                            frozen_dtype=job.config.model.frozen_dtype or None)


def _init_fn(job: Job):
  """key, backbone -> (train state, frozen): the one initialiser behind `_abstract` and `_fresh`."""
  init = _flow_init_fn(job)
  if not _distilling(job):
    return init

  def distill_init(key, backbone=None):  # the DMD state's shapes: student, critic and real score alike
    state, frozen = init(key, backbone)
    return _distill_state(job, state["params"], key), frozen

  return distill_init


def _distill_state(job: Job, params, key) -> dict:
  from hydra0_jax.distill import dmd  # noqa: PLC0415

  return dmd.init_state(params, job.tx, job.critic_tx, key, ema=job.optim.ema_decay is not None)


def _abstract(job: Job):
  """(abstract state, abstract frozen) as ShapeDtypeStructs with shardings (phase 4); no memory."""
  (state, frozen), (state_sh, frozen_sh) = parallel.abstract_with_shardings(
      _init_fn(job), jax.random.key(0), mesh=job.mesh, rules=job.rules)
  job.state_shardings, job.frozen_shardings = state_sh, frozen_sh
  return state, frozen


def _compiler_options(c) -> dict | None:
  """`train.compiler_options` ("KEY=VALUE" strings) as `jax.jit`'s compiler_options (None: XLA's defaults)."""
  options = tuple(c.train.get("compiler_options", ()))
  pairs = [str(o).split("=", 1) for o in options]
  if any(len(p) != 2 for p in pairs):
    raise ValueError(f"train.compiler_options: expected KEY=VALUE strings, got {options}")
  return dict(pairs) or None


def _fresh(job: Job, key, backbone=None):
  """Parameters and state created straight into their shardings (from `backbone` when pretrained)."""
  return jax.jit(_init_fn(job), out_shardings=(job.state_shardings, job.frozen_shardings),
                 compiler_options=_compiler_options(job.config))(key, backbone)


def _new_stage(job: Job, restored: dict, key) -> dict:
  """A step-0 train state from another run's trained parameters (`init_from`): its EMA when asked for and
  kept, fresh optimizer state, EMA copy and key."""
  params = restored["params"]
  if bool(job.config.init_from_ema) and restored.get("ema") is not None:
    params = restored["ema"]
  init = lambda p, k: step_lib.init_state(p, job.tx, k, ema=job.optim.ema_decay is not None)  # noqa: E731
  if _distilling(job):  # student, critic and real score from the causal run's parameters
    init = functools.partial(_distill_state, job)
  return jax.jit(init, out_shardings=job.state_shardings, compiler_options=_compiler_options(job.config))(params, key)


def load_backbone(model: world.WorldModel, path: str):
  """The pretrained backbone of `model` (one expert's tree) from `path` (model.pretrained), checked against
  `model.backbone`'s architecture."""
  from hydra0_jax.convert import load_pretrained  # noqa: PLC0415
  from hydra0_jax.convert.pretrained import expert_names  # noqa: PLC0415

  want = model.backbone
  # A two-expert checkpoint (Wan2.2-A14B) gives the expert this run tunes (model.expert): the trainer tunes
  # one at a time, from the whole checkpoint or from that expert's own directory.
  expert = model.expert
  experts = expert_names(path)
  if experts and expert is None:
    raise ValueError(f"model.pretrained: {path}: expected one expert's directory (the trainer tunes one at a "
                     f"time: <converted>/high or /low, high_noise_model/, transformer/) or model.expert naming one "
                     f"of them, got experts {experts} and no model.expert")
  # Any directory convert.load_pretrained reads (diffusers, official Wan, `python -m hydra0_jax.convert`
  # output), in the run's param_dtype, so the state matches its abstract twin (and later restores).
  config, params = load_pretrained(path, param_dtype=want.param_dtype, expert=expert if experts else None)
  fields = ("dim", "num_layers", "in_channels", "out_channels", "ffn_dim", "num_heads", "text_dim", "patch")
  if any(getattr(config, f) != getattr(want, f) for f in fields):
    describe = lambda c: ", ".join(f"{f} {getattr(c, f)}" for f in fields)  # noqa: E731
    raise ValueError(f"model.pretrained: {path}: expected a backbone with {describe(want)} (model.backbone), got "
                     f"{describe(config)}")
  return params


def restore_or_init(job: Job, workdir: str):
  """Phase 6: (state, frozen, data_state, source) by the resume order of resume.resume_plan."""
  c = job.config
  abstract_state, abstract_frozen = _abstract(job)
  plan = resume_lib.resume_plan(workdir, resume=c.resume or None, pretrained=c.model.pretrained or None,
                                init_from=c.init_from or None)
  key = jax.random.key(int(c.seed))
  if (_distilling(job) or _wam(job)) and plan.source not in ("workdir", "resume", "init"):
    what = "distils" if _distilling(job) else "post-trains (world action model)"
    raise ValueError(f"init_from: stage {c.stage!r} {what} a trained causal model: expected init_from (the causal "
                     f"run or its shipped weights) or a checkpoint to resume, got a start from {plan.source!r}")
  if _wam(job) and plan.source == "init":  # another model (no heads, other LoRA): train/wam.py maps it over
    from hydra0_jax.train import wam  # noqa: PLC0415

    state, frozen = wam.start_from(job, plan, key)
    _log0(f"initialised the world action model from {plan.path} (step {plan.step})")
    return state, frozen, None, plan
  if plan.format == "weights":  # a shipped model (train/weights.py): its parameters, split by this run's filter
    trainable, frozen = weights.fill(plan.path, abstract_state["params"], abstract_frozen)
    _log0(f"initialised from the weights in {plan.path} (exported at step {plan.step})")
    return _new_stage(job, {"params": trainable}, key), frozen, None, plan
  if plan.format == "orbax":
    target = abstract_state
    if plan.source == "init" and _distilling(job):  # the causal run's checkpoint holds a flow-stage state
      (target, _), _ = parallel.abstract_with_shardings(_flow_init_fn(job), jax.random.key(0), mesh=job.mesh,
                                                        rules=job.rules)
    with checkpoint.Checkpointer(plan.path, read_only=True) as reader:
      restored = reader.restore(target, plan.step)
    frozen = abstract_frozen  # an empty state when everything is trained
    if jax.tree.leaves(abstract_frozen):
      expect = (restored.metadata or {}).get("frozen_fingerprint")  # refuses another backbone's weights
      frozen = frozen_lib.restore_frozen(plan.frozen or checkpoint.frozen_dir(workdir), abstract_frozen,
                                         expect=expect)
    _log0(f"restored step {restored.step} from {plan.path} ({plan.source})")
    if plan.source == "init":
      return _new_stage(job, restored.state, key), frozen, None, plan
    return restored.state, frozen, restored.data_state, plan
  if plan.format == "frozen":
    backbone = frozen_lib.restore_frozen(plan.path, abstract_frozen)
    state, _ = _fresh(job, key)
    return state, backbone, None, plan
  if plan.format == "diffusers":
    state, frozen = _fresh(job, key, load_backbone(job.model, plan.path))
    return state, frozen, None, plan
  if job.model.lora_spec is not None:
    raise ValueError("model.lora_rank: LoRA on a freshly initialised backbone trains nothing (Wan's "
                     "zero-initialised head makes every gradient zero); set model.pretrained or "
                     "model.lora_rank = 0 with model.trainable = ('.*',)")
  state, frozen = _fresh(job, key)
  return state, frozen, None, plan


def _metadata(job: Job, frozen_fingerprint: dict | None) -> dict:
  return {"config": json.loads(job.config.to_json_best_effort()), "model": repr(job.model),
          "devices": jax.device_count(), "processes": jax.process_count(),
          "frozen_fingerprint": frozen_fingerprint}


def _interval_scalars(history: list[dict], elapsed: float, batch_size: int, input_wait: float = 0.0) -> dict:
  """Means over the log interval (losses per flow mode and per dataset weighted by their counts).
  `input_wait_frac`: the share of the interval the loop's thread spent waiting for its next inputs. Steps
  are dispatched asynchronously, so near 1 the device idles on the input pipeline; near 0 the loop runs
  ahead of the device and the step bounds the rate."""
  fetched = jax.device_get(history)
  out = {"loss": float(np.mean([m["loss"] for m in fetched])),
         "grad_norm": float(np.mean([m["grad_norm"] for m in fetched])),
         "learning_rate": float(fetched[-1]["learning_rate"]),
         "steps_per_s": len(fetched) / max(elapsed, 1e-9), "samples_per_s": len(fetched) * batch_size / max(elapsed, 1e-9),
         "input_wait_frac": input_wait / max(elapsed, 1e-9)}
  from hydra0_jax.train.objective import MODE_NAMES  # noqa: PLC0415

  mode_sum = np.sum([m["mode_loss_sum"] for m in fetched], axis=0)
  mode_count = np.sum([m["mode_count"] for m in fetched], axis=0)
  for i, name in enumerate(MODE_NAMES):
    if mode_count[i]:
      out[f"loss_mode_{name}"] = float(mode_sum[i] / mode_count[i])
  if "generator_updates" in fetched[0]:  # stage "dmd": the generator's metrics over the iterations that made one
    made = np.asarray([m["generator_updates"] for m in fetched], np.float64)
    if made.sum():
      for name in ("dmd_loss", "generator_grad_norm", "dmd_direction", "dmd_normaliser"):
        out[name] = float(np.sum(made * np.asarray([m[name] for m in fetched], np.float64)) / made.sum())
    out["generator_updates"] = int(made.sum())
  for name in ("flow_loss", "act_loss", "state_loss", "vel_loss"):  # stage "wam": the terms of L_WAM
    if name in fetched[0]:
      out[name] = float(np.mean([m[name] for m in fetched]))
  data_sum = np.sum([m["dataset_loss_sum"] for m in fetched], axis=0)
  data_count = np.sum([m["dataset_count"] for m in fetched], axis=0)
  if len(data_sum) > 1:
    for i in range(len(data_sum)):
      if data_count[i]:
        out[f"loss_dataset_{i}"] = float(data_sum[i] / data_count[i])
  return out


def _check_finite(history: list[dict], infos: list[dict], first_step: int) -> None:
  finite = jax.device_get([m["finite"] for m in history])
  for i, ok in enumerate(finite):
    if not bool(ok):
      info = infos[i]
      ids = [f"{e}/{cam}#{w}" for e, cam, w in zip(info["episode_id"], info["camera"], info["window_index"])]
      raise NonFiniteLoss(f"step {first_step + i + 1}: the loss or gradient norm is not finite; the batch's "
                          f"episodes (episode/camera#window): {', '.join(ids)}")


def _deadline(c, now: float) -> float | None:
  """When the loop stops on the clock (Unix seconds), or None: `train.max_minutes` after `now` (the loop's
  start) or `train.stop_at`, whichever comes first (0 for either: not that limit)."""
  deadlines = [now + 60.0 * float(c.train.max_minutes)] if c.train.max_minutes else []
  deadlines += [float(c.train.stop_at)] if c.train.get("stop_at") else []
  return min(deadlines) if deadlines else None


def _past(deadline: float) -> bool:
  """Whether the wall-clock budget is spent, decided by process 0 for every process (hosts whose clocks
  disagreed would stop at different steps and leave the others waiting in a collective)."""
  past = time.time() > deadline
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # noqa: PLC0415

    past = bool(multihost_utils.broadcast_one_to_all(np.asarray(past)))
  return past


def run(c) -> dict:
  """Trains by config `c` (a `base_config()`-shaped ConfigDict); returns the summary it writes."""
  started = time.time()
  workdir = os.path.abspath(c.workdir)
  # 1. mesh
  distributed = distributed_lib.initialize_distributed(c.distributed)
  job = build_job(c)
  _log0(f"devices: {jax.device_count()} ({jax.devices()[0].platform}), processes: {jax.process_count()}, mesh "
        f"{dict(job.mesh.shape)}, preset {c.mesh.preset}")
  # 2. data
  data_lib.ensure_corpus(c, log=_log0)
  local_batch = data_lib.local_batch_size(int(c.data.batch_size))
  pcfg = config_lib.make_pipeline_config(c, job.codec, job.model, batch_size=local_batch,
                                         stack_video=bool(c.data.stack_video))
  # 4 + 6. shardings, then restore or init straight into them
  state, frozen, data_state, plan = restore_or_init(job, workdir)
  iterator = pipeline.make_iterator(data_lib.specs(c, "train"), pcfg, data_state)
  start_step = int(jax.device_get(state["step"]))
  _log0(f"start: {plan.source} at step {start_step}; trainable {world.count_params(state['params']):,} "
        f"frozen {world.count_params(frozen):,} parameters")
  _log0(parallel.describe(job.mesh, job.state_shardings["params"], state["params"]))
  fingerprint = None
  if jax.tree.leaves(frozen):  # written once; every checkpoint refers to it by its fingerprint
    fingerprint = frozen_lib.save_frozen(checkpoint.frozen_dir(workdir), frozen)
  # 5. step
  objective = config_lib.make_objective(c)

  def train_step(state, frozen, batch, codec):  # the codec is an argument: a VAE's weights are inputs
    if _wam(job):
      from hydra0_jax.train import wam  # noqa: PLC0415

      return wam.make_train_step(job.model, objective, config_lib.make_wam(c), job.tx, job.optim,
                                 num_datasets=len(c.data.roots), codec=codec)(state, frozen, batch)
    if _distilling(job):
      from hydra0_jax.distill import dmd  # noqa: PLC0415

      return dmd.make_distill_step(job.model, objective, config_lib.make_sample_settings(c), config_lib.make_dmd(c),
                                   job.tx, job.critic_tx, job.optim, num_datasets=len(c.data.roots),
                                   codec=codec)(state, frozen, batch)
    return step_lib.make_train_step(job.model, objective, job.tx, job.optim, num_datasets=len(c.data.roots),
                                    codec=codec)(state, frozen, batch)

  with parallel.use_rules(job.mesh, job.rules):
    jitted = jax.jit(train_step, in_shardings=(job.state_shardings, job.frozen_shardings, None, None),
                     out_shardings=(job.state_shardings, None), donate_argnums=(0,),
                     compiler_options=_compiler_options(c))
  # 7. loop
  total = int(c.train.steps)
  log = logs.TrainLog(workdir, total_steps=total, start_step=start_step, enabled=jax.process_index() == 0,
                      progress=bool(c.train.progress))
  history, infos, interval_start, step, waited = [], [], time.time(), start_step, 0.0
  sampler = evaluate.Evaluator(job, workdir)
  ckpt = checkpoint.Checkpointer(checkpoint.checkpoint_dir(workdir), keep=int(c.train.keep_checkpoints),
                                 interval=int(c.train.checkpoint_every), async_save=bool(c.train.async_checkpoint))

  def to_device(host_batch):
    arrays, info = data_lib.model_inputs(host_batch, job.text_encoder)
    return parallel.global_batch_from_local(arrays, job.mesh, job.rules), info

  # Step 7 reads (device batch, host info) from `inputs`; checkpoints take `inputs.get_state()`.
  inputs = data_lib.step_inputs(iterator, to_device, int(c.data.get("device_prefetch", 0)))
  deadline = _deadline(c, time.time())
  try:
    while step < total:
      if deadline is not None and step % int(c.train.log_every) == 0 and _past(deadline):
        log.write(f"train.max_minutes = {c.train.max_minutes} / train.stop_at = {c.train.get('stop_at', 0)} "
                  f"reached at step {step}: stopping")
        break
      asked = time.time()
      batch, info = next(inputs)
      waited += time.time() - asked
      with parallel.use_rules(job.mesh, job.rules):
        state, metrics = jitted(state, frozen, batch, job.codec)
      step += 1
      history.append(metrics)
      infos.append(info)
      log.advance()
      if step % int(c.train.log_every) == 0 or step == total:
        _check_finite(history, infos, step - len(history))
        log.log(step, _interval_scalars(history, time.time() - interval_start, int(c.data.batch_size), waited))
        history, infos, interval_start, waited = [], [], time.time(), 0.0
      if step % int(c.train.checkpoint_every) == 0:
        ckpt.save(step, state, data_state=inputs.get_state(), metadata=_metadata(job, fingerprint))
      if c.train.sample_every and step % int(c.train.sample_every) == 0 and step != total:
        log.log_eval(step, sampler.run(state, frozen, step, final=False))
    if history:  # a stop between log steps
      _check_finite(history, infos, step - len(history))
      log.log(step, _interval_scalars(history, time.time() - interval_start, int(c.data.batch_size), waited))
    if step > start_step and step not in ckpt.all_steps():  # the last step is always saved
      ckpt.save(step, state, data_state=inputs.get_state(), metadata=_metadata(job, fingerprint), force=True)
    # 8. eval
    final = sampler.run(state, frozen, step, final=True)
    log.log_eval(step, final)
  finally:
    inputs.close()
    ckpt.close()
    log.close()
  summary = {"workdir": workdir, "steps": step, "start": plan.source, "start_step": start_step,
             "wall_s": time.time() - started, "distributed": distributed, "eval": final,
             "checkpoints": checkpoint.checkpoint_dir(workdir), "metrics": log.path,
             "samples": sampler.sample_dir}
  if jax.process_index() == 0:
    write_json(os.path.join(workdir, "summary.json"), summary)
  return summary
