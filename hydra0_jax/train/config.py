"""The training configuration: every key with its default, and the typed objects built from it.

Experiment files in `configs/` (architecture.md §2, §4 "Configs") start from `base_config()`, override what they
change and return `config.lock()`-ed dicts, so `--config.model.dimm=...` (a misspelt key) is an error.
Sections: workdir/seed/resume (checkpoint.py's resume order), mesh (parallel.py), data (the corpus,
windows and the grain pipeline), model (backbone, condition adapter, LoRA, codec, text), objective,
optim, distill (stage "dmd"), wam (stage "wam": the world action model's targets, heads and loss weights),
train (loop cadence), eval (held-out sampling and metrics).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os

import ml_collections

from hydra0_jax.data import pipeline, targets
from hydra0_jax.flow import sampling
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import configs as dit_configs
from hydra0_jax.models import action_heads, lora, text, world
from hydra0_jax.rollout import SampleSettings
from hydra0_jax.train.objective import Objective
from hydra0_jax.train.step import OptimConfig

LORA_TARGETS = {"backbone": lora.BACKBONE_TARGETS, "self_attn": lora.SELF_ATTN_TARGETS}


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.workdir = "runs/train"
  c.seed = 0
  c.resume = ""  # another run's checkpoint directory (or a step inside it): start from its state
  # Another run (as for resume): start a new stage from its trained parameters only (fresh optimizer, step 0,
  # fresh data order), its EMA when init_from_ema and it kept one: the causal stage from the bidirectional run.
  c.init_from = ""
  c.init_from_ema = True
  c.distributed = "auto"  # distributed.initialize_distributed mode: auto | none | slurm | tpu | explicit
  # What the run trains: "flow" (the world model, bidirectional or causal: flow matching, paper §2.2-2.3),
  # "dmd" (the few-step causal student by self-forcing DMD2, §2.3 / distill/dmd.py; init_from the causal run) or
  # "wam" (the world action model: object-flow condition, action and state heads, §2.4 / train/wam.py; init_from
  # the causal run).
  c.stage = "flow"

  c.mesh = ml_collections.ConfigDict()
  c.mesh.data, c.mesh.fsdp, c.mesh.tensor, c.mesh.context = -1, 1, 1, 1
  c.mesh.preset = "dp"  # parallel.PRESETS: dp | fsdp | fsdp_tp | fsdp_cp

  c.data = ml_collections.ConfigDict()
  c.data.roots = ("runs/data/tiny",)  # one or more corpora (docs/data_format.md)
  c.data.weights = (1.0,)  # multi-embodiment mixture weights, one per root
  c.data.generate_preset = "tiny"  # generate the built-in corpus at roots[0] if missing ("" : never)
  c.data.generate_episodes = 32
  c.data.generate_workers = 2
  c.data.generate_wrist = True  # render the wrist camera of the generated corpus (False: external cameras only)
  c.data.window = 17  # frames per window (81 for the paper's windows)
  c.data.fps = 16.0
  c.data.filters = ("static", "frozen_gripper", "caption")  # data/windows.py FILTERS that decide `keep`
  c.data.floor_px = 50.0  # static / frozen-gripper floor at 480p, for 81-frame windows (paper §3)
  c.data.static_tracks = "all"  # the static filter over "all" tracks (paper) or "foreground" (fixed cameras)
  c.data.resolution = ()  # (W, H) of the model input; () the stored one
  c.data.cameras = ()  # () every camera
  c.data.batch_size = 8  # global batch
  c.data.max_tracks = 1024
  c.data.probs = sampling.DEFAULT_PROBS  # flow modes none / embodiment / object / all (architecture.md §1.2)
  c.data.num_threads = 2
  c.data.prefetch = 4
  c.data.batch_prefetch = 2  # collated batches kept ready by a background thread (0: none)
  # Steps' inputs moved onto the device ahead of the step by a background thread (train/data.py DevicePrefetch),
  # so the transfer overlaps the step (0: none, the loop's own thread transfers between steps).
  c.data.device_prefetch = 2
  # False: the training pipeline hands the video over as one array per sample (parallel.Rows), which each device
  # stacks itself, so the host does not copy a batch's video once more before the transfer: 4 -> 8 steps/s for
  # small_flow alone on an H200 (docs/perf.md, 2026-12-25). Evaluation always stacks (it reads the video).
  c.data.stack_video = False
  c.data.cache_gb = 0.0  # keep this many GiB of decoded windows in host memory (small corpora: all of it)
  c.data.eval_splits = ("val", "test")  # held-out windows of the training embodiments
  c.data.heldout_splits = ("train", "val", "test")  # windows of held-out embodiments (zero-shot), any split
  c.data.eval_keep_only = False  # also evaluate windows the filters dropped from training

  c.model = ml_collections.ConfigDict()
  c.model.backbone = "custom"  # a models.configs.CONFIGS name, or "custom" (the sizes below)
  # A two-expert backbone (wan2.2-i2v-a14b): the expert trained, "high" (motion condition, t in [boundary, 1000])
  # or "low" (pristine condition, t in [0, boundary]); its timestep range is the objective's unless t_min / t_max
  # narrow it. "" for single-expert backbones.
  c.model.expert = ""
  # A custom backbone of two experts (Wan2.2-A14B's layout at another size, e.g. a tiny one for tests): > 0 is the
  # boundary timestep between them (A14B: 900); 0 for one model. Named backbones carry their own.
  c.model.custom_boundary = 0.0
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 128, 512, 4, 4
  c.model.text_dim, c.model.text_len = 64, 32
  c.model.dtype = "float32"
  c.model.param_dtype = "float32"
  c.model.frozen_dtype = ""  # store the frozen base in this dtype (e.g. "bfloat16"); "" keeps param_dtype
  c.model.remat = "none"
  c.model.attention = "auto"
  c.model.condition = "side_input"  # models.world.CONDITIONS
  c.model.pretrained = ""  # any directory convert.load_pretrained reads (diffusers, official Wan, converted; one expert)
  c.model.lora_rank = 0  # 0: no LoRA (train the `trainable` set fully)
  c.model.lora_alpha = 0.0  # 0: = rank
  c.model.lora_targets = "backbone"  # backbone (q, k, v, o, FFN) | self_attn
  c.model.trainable = lora.DEFAULT_TRAINABLE  # regexes of trained non-LoRA params; (".*",) = everything
  c.model.splat_impl = "scatter"
  c.model.beta, c.model.top_k = 220.0, 2
  c.model.action_dim = 20  # native action: 10 per end effector, two end effectors at most
  # What is diffused and what the network outputs (models/world.py WorldModel): Wan's ("latents", "velocity")
  # for pretrained backbones; ("change", "sample") for models trained from scratch (a fresh model then
  # predicts the first frame held still and learns only the motion).
  c.model.target = "latents"  # latents | change
  c.model.prediction = "velocity"  # velocity | sample
  # none | warp | pixel_warp (change + sample + action flow: the network adds to the flow-warped first frame; warp
  # in latents, pixel_warp in pixels through the codec, which must be weight-free: dct or pixel_shuffle)
  c.model.prior = "none"
  c.model.warp_erase = False  # pixel_warp: also put a background estimate where the robot was (flow/warp.py)
  # target "change": keep the observed first frame's detail only where a latent cell's change RMS is below this
  # (rollout.decode); 0: everywhere
  c.model.still_detail_tau = 0.0
  c.model.codec = "dct"  # dct (lossy, Wan-like rate) | pixel_shuffle (lossless) | wan2.1-vae | wan2.2-vae
  c.model.codec_path = ""  # wan2.x-vae: a diffusers AutoencoderKLWan dir, an official .safetensors or a converted dir
  c.model.codec_stride = 4
  c.model.codec_channels = 16  # dct: kept coefficients per latent cell
  c.model.text_encoder = "hashed"  # hashed | stored | umt5
  c.model.text_embeddings = ""  # .npz for "stored" (python -m hydra0_jax.convert.text_embeddings writes it)
  # "umt5": the encoder run online (models/umt5_text.py): any umT5 checkpoint convert.load_pretrained reads (a
  # UMT5EncoderModel dir, a diffusers Wan pipeline, official-layout safetensors) and its tokenizer.json ("":
  # the checkpoint's tokenizer/ folder); dtype "" = model.dtype (compute and storage; Wan keeps it in bf16).
  c.model.text_encoder_path = ""
  c.model.text_tokenizer = ""
  c.model.text_encoder_dtype = ""
  c.model.text_batch_size = 8

  c.objective = ml_collections.ConfigDict()
  c.objective.timestep_method = "shifted"
  c.objective.shift = 5.0
  c.objective.chunk_frames = 0  # 0: one noise level per sample
  c.objective.text_dropout = 0.0
  c.objective.t_min, c.objective.t_max = 0.0, 1000.0  # timestep range (default: model.expert's, if any)
  # The causal model (§2.3): [clean ; noisy] teacher forcing, one noise level per chunk_frames (7), attention
  # capped to max_frames latent frames (24); its evaluation and generation then sample chunk by chunk.
  c.objective.teacher_forcing = False
  c.objective.max_frames = 24
  c.objective.loss_space = "velocity"  # velocity (v-loss, Wan) | sample (sigma^2-weighted: the x-loss)

  c.optim = ml_collections.ConfigDict(dataclasses.asdict(OptimConfig()))
  c.optim.clip_norm = 1.0
  c.optim.ema_decay = 0.0  # 0: no EMA

  # stage = "dmd": the student's optimizer is `optim` (one step per generator update); the critic's is
  # `optim` with these changes. Its evaluation samples with num_steps re-noising steps per chunk.
  c.distill = ml_collections.ConfigDict()
  c.distill.num_steps = 4  # denoising steps per chunk of the student
  c.distill.critic_updates = 5  # critic updates per generator update (DMD2's two time-scale rule)
  c.distill.critic_warmup = 0  # iterations at the start that train the critic alone (distill/dmd.py)
  c.distill.exit_step = "random"  # random (self-forcing) | last
  c.distill.score_t_min, c.distill.score_t_max = 20.0, 980.0  # score-noise and critic timesteps
  c.distill.critic_learning_rate = 2e-5
  c.distill.critic_b1, c.distill.critic_b2 = 0.0, 0.999
  c.distill.critic_weight_decay = 0.0

  # stage = "wam" (paper §2.4, eq. world_action_objective): L_flow + head_weight (L_act + L_state + vel_weight
  # L_vel). The per-frame targets (data/targets.py) are zero-padded to the widths; set model.lora_rank = 32,
  # model.lora_targets = "self_attn" and model.trainable = the motion input projection (configs/small_wam.py).
  c.wam = ml_collections.ConfigDict()
  c.wam.action = "joint_targets"  # joint_targets | ee_action
  c.wam.action_dim = 12
  c.wam.state = "ee_state"  # ee_state | qpos
  c.wam.state_dim = 16
  c.wam.hidden = 1024  # the heads' MLP width
  c.wam.head_weight = 0.1  # lambda_h
  c.wam.vel_weight = 0.1  # lambda_v
  c.wam.huber_delta = 1.0
  c.wam.object_only = True  # condition on object tracks only (embodiment and scene tracks dropped)

  c.train = ml_collections.ConfigDict()
  c.train.steps = 1000
  c.train.log_every = 10
  c.train.checkpoint_every = 200
  c.train.keep_checkpoints = 3
  c.train.async_checkpoint = True
  c.train.sample_every = 500  # 0: only at the end
  c.train.progress = True
  c.train.max_minutes = 0.0  # stop (checkpoint + final eval) once this much time is spent, checked at log steps; 0: none
  # The same stop at an absolute time (Unix seconds; 0: none), whichever of the two comes first: a job on a
  # machine lent for a fixed time passes its end, whatever the start-up (index, restore, compile) costs.
  c.train.stop_at = 0.0
  # XLA options ("KEY=VALUE") for the trainer's own jits (init, train step), e.g. "xla_backend_optimization_level=0":
  # the same numerics with much faster CPU compiles, for smoke runs and the tests' tiny models.
  c.train.compiler_options = ()

  c.eval = ml_collections.ConfigDict()
  c.eval.num_windows = 4  # held-out windows per split sampled for PSNR / SSIM / EPE
  c.eval.train_windows = 0  # also this many training windows (split "train"; train/evaluate.py: memorisation)
  # The flow the evaluated windows are conditioned on: "embodiment" (the robot's own, as at deployment), or the
  # ablations "none" (does the model use the flow at all?), "object", "all"; eval.flow_tracks > 0 draws exactly
  # that many tracks (clipped to the pool) instead of the training ranges (train/evaluate.py).
  c.eval.flow_mode = "embodiment"
  c.eval.flow_tracks = 0
  c.eval.panel_windows = 8  # of which the first this many go into the sample panel video
  c.eval.num_steps = 20
  c.eval.shift = 5.0
  c.eval.sampler = "unipc"
  c.eval.guidance = 0.0
  c.eval.use_ema = True
  c.eval.flow_epe = True  # track generated videos from the GT frame-0 points (gripper / object EPE)
  c.eval.fvd = False  # final FVD per split (eval/fvd.py: I3D of 16-frame clips; slow on CPU, needs its weights)
  c.eval.lpips = "alex"  # final LPIPS trunk: alex | vgg | "" (none); weights: eval/lpips.py (left out if not found)
  return c


def dit_config(c: ml_collections.ConfigDict, latent_channels: int) -> dit_configs.DiTConfig:
  m = c.model
  extra = dict(dtype=m.dtype, param_dtype=m.param_dtype, remat=m.remat, attention=m.attention)
  channels = latent_channels + (4 + latent_channels if m.condition == "i2v" else 0)
  if m.backbone == "custom":
    names, boundary = _backbone_experts(c)
    experts = dict(experts=names, boundary=boundary) if names else {}
    return dit_configs.DiTConfig(in_channels=channels, out_channels=latent_channels, dim=m.dim, ffn_dim=m.ffn_dim,
                                 num_heads=m.num_heads, num_layers=m.num_layers, text_dim=m.text_dim,
                                 text_len=m.text_len, **experts, **extra)
  if m.backbone not in dit_configs.CONFIGS:
    raise ValueError(f"model.backbone: expected 'custom' or one of {sorted(dit_configs.CONFIGS)}, got {m.backbone!r}")
  return dataclasses.replace(dit_configs.CONFIGS[m.backbone], **extra)  # experts kept: model.expert picks one


# Latent channels and strides of the codecs a config may name (the Wan VAEs: Wan2.1 4x8x8 / 16 channels,
# Wan2.2 4x16x16 / 48 channels; notes motion_conditioning.md §3.1).
VAE_CODECS = {"wan2.1-vae": (16, 8), "wan2.2-vae": (48, 16)}


def codec_channels(c: ml_collections.ConfigDict) -> int:
  """Latent channels of `model.codec` without building it (abstract, paper-scale configs)."""
  if c.model.codec == "pixel_shuffle":
    return 4 * 3 * int(c.model.codec_stride) ** 2
  if c.model.codec == "dct":
    return int(c.model.codec_channels)
  if c.model.codec in VAE_CODECS:
    return VAE_CODECS[c.model.codec][0]
  raise ValueError(f"model.codec: expected 'dct', 'pixel_shuffle' or one of {sorted(VAE_CODECS)}, got "
                   f"{c.model.codec!r}")


def make_codec(c: ml_collections.ConfigDict):
  if c.model.codec == "pixel_shuffle":
    return codec_lib.PixelShuffleCodec(spatial_stride=c.model.codec_stride)
  if c.model.codec == "dct":
    return codec_lib.DCTCodec(spatial_stride=int(c.model.codec_stride), channels=int(c.model.codec_channels))
  codec_channels(c)  # validates the name
  from hydra0_jax.convert import load_pretrained  # noqa: PLC0415 (only the VAE codecs need it)
  from hydra0_jax.models import vae  # noqa: PLC0415

  channels, stride = VAE_CODECS[c.model.codec]
  path = str(c.model.codec_path)
  if not path:
    raise ValueError(f"model.codec_path: expected the checkpoint of model.codec {c.model.codec!r} (a diffusers "
                     f"AutoencoderKLWan directory, an official Wan VAE .safetensors file or a "
                     f"`python -m hydra0_jax.convert` output), got ''")
  try:
    # The VAE computes in the model's dtype (bf16 for speed on accelerators); its parameters stay fp32.
    # No architecture check by name (a small VAE of the same family is fine): z and stride are checked below.
    config, params = load_pretrained(path, model=None, dtype=c.model.dtype)
  except (OSError, ValueError) as err:
    raise ValueError(f"model.codec_path: could not load a Wan VAE from {path!r}: {err}") from err
  if not isinstance(config, vae.VAEConfig):
    raise ValueError(f"model.codec_path: expected a Wan VAE checkpoint, got a {type(config).__name__} in {path}")
  if (config.z_dim, config.spatial_stride) != (channels, stride):
    raise ValueError(f"model.codec_path: expected a {c.model.codec} checkpoint ({channels} latent channels, "
                     f"spatial stride {stride}), got {config.z_dim} channels, stride {config.spatial_stride} "
                     f"in {path}")
  return vae.WanVAECodec(config, params)


def make_world_model(c: ml_collections.ConfigDict) -> world.WorldModel:
  m = c.model
  if m.lora_targets not in LORA_TARGETS:
    raise ValueError(f"model.lora_targets: expected one of {sorted(LORA_TARGETS)}, got {m.lora_targets!r}")
  spec = None
  if m.lora_rank:
    spec = lora.LoRASpec(rank=int(m.lora_rank), alpha=float(m.lora_alpha or m.lora_rank),
                         targets=LORA_TARGETS[m.lora_targets])
  channels = codec_channels(c)
  heads = None
  if stage(c) == "wam":
    heads = action_heads.HeadsSpec(action_dim=int(c.wam.action_dim), state_dim=int(c.wam.state_dim),
                                   hidden=int(c.wam.hidden), slots=4)
  backbone = dit_config(c, channels)
  if bool(backbone.experts) != bool(m.expert):
    want = f"one of {backbone.experts} (the trainer tunes one expert)" if backbone.experts else \
        "'' (a single-expert backbone)"
    raise ValueError(f"model.expert: expected {want} for model.backbone {m.backbone!r}, got {m.expert!r}")
  return world.WorldModel(backbone, condition=m.condition, latent_channels=channels,
                          lora_spec=spec, trainable=tuple(m.trainable), action_dim=int(m.action_dim),
                          beta=float(m.beta), top_k=int(m.top_k), splat_impl=m.splat_impl,
                          target=str(m.target), prediction=str(m.prediction), prior=str(m.prior), heads=heads,
                          warp_codec=_warp_codec(c), warp_erase=bool(m.warp_erase),
                          still_detail_tau=float(m.still_detail_tau), expert=str(m.expert) or None)


def _warp_codec(c: ml_collections.ConfigDict):
  """The codec of prior "pixel_warp" (the training codec, weight-free), else None."""
  if c.model.prior != "pixel_warp":
    return None
  if c.model.codec not in ("dct", "pixel_shuffle"):
    raise ValueError(f"model.prior: 'pixel_warp' encodes the warped frames inside every step: expected model.codec "
                     f"'dct' or 'pixel_shuffle', got {c.model.codec!r} (prior 'warp' works in latents)")
  return make_codec(c)


def make_text_encoder(c: ml_collections.ConfigDict, model: world.WorldModel):
  m = c.model
  if m.text_encoder == "hashed":
    return text.HashedTextEncoder(dim=model.backbone.text_dim, length=model.backbone.text_len)
  if m.text_encoder == "stored":
    encoder = text.StoredTextEmbeddings(m.text_embeddings)
    if encoder.dim != model.backbone.text_dim:
      raise ValueError(f"model.text_embeddings: expected width text_dim = {model.backbone.text_dim}, got "
                       f"{encoder.dim} in {m.text_embeddings}")
    return encoder
  if m.text_encoder == "umt5":
    if not m.text_encoder_path:
      raise ValueError("model.text_encoder_path: expected a umT5 checkpoint for text_encoder 'umt5', got ''")
    from hydra0_jax.convert.umt5 import load_text_encoder  # noqa: PLC0415 (only the umT5 encoder needs it)

    dtype = m.text_encoder_dtype or m.dtype
    encoder = load_text_encoder(m.text_encoder_path, m.text_tokenizer or None, length=model.backbone.text_len,
                                batch_size=int(m.text_batch_size), dtype=dtype, param_dtype=dtype)
    if encoder.dim != model.backbone.text_dim:
      raise ValueError(f"model.text_encoder_path: expected width text_dim = {model.backbone.text_dim}, got "
                       f"d_model {encoder.dim} in {m.text_encoder_path}")
    return encoder
  raise ValueError(f"model.text_encoder: expected 'hashed', 'stored' or 'umt5', got {m.text_encoder!r}")


def from_file(path: str) -> ml_collections.ConfigDict:
  """`get_config()` of a config file: for an experiment built on another (configs/small_native.py)."""
  spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(path))[0], path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def expert_t_range(c: ml_collections.ConfigDict) -> tuple[float, float] | None:
  """The timesteps of `model.expert` ([boundary, 1000] high, [0, boundary] low; `WorldModel.expert_t_range`)."""
  experts, boundary = _backbone_experts(c)
  if not c.model.expert or c.model.expert not in experts:
    return None  # no expert (make_world_model names a wrong one)
  return (float(boundary), 1000.0) if c.model.expert == experts[0] else (0.0, float(boundary))


def _backbone_experts(c: ml_collections.ConfigDict) -> tuple[tuple[str, ...], float | None]:
  """(experts, boundary) of `model.backbone` without building it: a named backbone's, or the custom one's
  (`model.custom_boundary`)."""
  if c.model.backbone == "custom":
    boundary = float(c.model.custom_boundary)
    if not 0.0 <= boundary < 1000.0:
      raise ValueError(f"model.custom_boundary: expected 0 (one model) or a timestep in (0, 1000), got {boundary}")
    return (("high", "low"), boundary) if boundary else ((), None)
  named = dit_configs.CONFIGS.get(c.model.backbone)
  return (named.experts, named.boundary) if named is not None else ((), None)


def make_objective(c: ml_collections.ConfigDict) -> Objective:
  o = c.objective
  t_range = None if (float(o.t_min), float(o.t_max)) == (0.0, 1000.0) else (float(o.t_min), float(o.t_max))
  expert = expert_t_range(c)
  if expert is not None and t_range is None:
    t_range = expert
  elif expert is not None and not expert[0] <= t_range[0] <= t_range[1] <= expert[1]:
    raise ValueError(f"objective.t_min, t_max: expected a range inside model.expert {c.model.expert!r}'s timesteps "
                     f"{list(expert)}, got {[float(o.t_min), float(o.t_max)]}")
  return Objective(timestep_method=o.timestep_method, shift=float(o.shift), chunk_frames=int(o.chunk_frames) or None,
                   text_dropout=float(o.text_dropout), t_range=t_range, teacher_forcing=bool(o.teacher_forcing),
                   max_frames=int(o.max_frames) or None, loss_space=str(o.loss_space))


def make_optim(c: ml_collections.ConfigDict) -> OptimConfig:
  values = dict(c.optim)
  values["clip_norm"] = float(values["clip_norm"]) or None
  values["ema_decay"] = float(values["ema_decay"]) or None
  return OptimConfig(**values)


STAGES = ("flow", "dmd", "wam")


def stage(c: ml_collections.ConfigDict) -> str:
  if c.stage not in STAGES:
    raise ValueError(f"stage: expected one of {STAGES}, got {c.stage!r}")
  return str(c.stage)


def make_critic_optim(c: ml_collections.ConfigDict) -> OptimConfig:
  """The DMD critic's optimizer: `optim` with distill.critic_* (no EMA)."""
  d = c.distill
  return dataclasses.replace(make_optim(c), learning_rate=float(d.critic_learning_rate), b1=float(d.critic_b1),
                             b2=float(d.critic_b2), weight_decay=float(d.critic_weight_decay), ema_decay=None)


def make_dmd(c: ml_collections.ConfigDict):
  from hydra0_jax.distill.dmd import DMDConfig  # noqa: PLC0415

  d = c.distill
  return DMDConfig(critic_updates=int(d.critic_updates), exit_step=str(d.exit_step),
                   critic_warmup=int(d.get("critic_warmup", 0)),
                   score_t_range=(float(d.score_t_min), float(d.score_t_max)))


def robot_targets(c: ml_collections.ConfigDict) -> targets.RobotTargets:
  """The world action model's per-frame targets (`wam.*`; data/targets.py)."""
  w = c.wam
  return targets.RobotTargets(action=str(w.action), action_dim=int(w.action_dim), state=str(w.state),
                              state_dim=int(w.state_dim))


def make_wam(c: ml_collections.ConfigDict):
  from hydra0_jax.train.wam import WAMConfig  # noqa: PLC0415

  w = c.wam
  return WAMConfig(head_weight=float(w.head_weight), vel_weight=float(w.vel_weight),
                   huber_delta=float(w.huber_delta), object_only=bool(w.object_only))


def make_pipeline_config(c: ml_collections.ConfigDict, codec, model: world.WorldModel, *, batch_size: int,
                         **overrides) -> pipeline.PipelineConfig:
  d = c.data
  return pipeline.PipelineConfig(
      batch_size=batch_size, seed=int(c.seed), max_tracks=int(d.max_tracks),
      resolution=tuple(d.resolution) or None, sampling=sampling.SamplingConfig(probs=tuple(d.probs)),
      temporal_stride=codec.temporal_stride, codec=None, include_video=True,  # encoded on the device
      cache_bytes=int(float(d.cache_gb) * 2**30),
      action_dim=model.action_dim if model.condition == "native_action" else None,
      robot_targets=robot_targets(c) if stage(c) == "wam" else None, num_threads=int(d.num_threads), prefetch=int(d.prefetch),
      batch_prefetch=int(d.batch_prefetch), **overrides)


def make_sample_settings(c: ml_collections.ConfigDict, **overrides) -> SampleSettings:
  """The evaluation's sampler; a teacher-forced (causal) run samples chunk by chunk with its chunk and cap."""
  e, o = c.eval, c.objective
  causal = {}
  if o.teacher_forcing:
    causal = dict(chunk_frames=int(o.chunk_frames), max_frames=int(o.max_frames) or None)
  # A network that predicts the clean sample gets untruncated timesteps (schedule "wan_exact"), so the velocity it
  # implies is exact at the sampler's sigma; Wan's integer timesteps otherwise.
  grid = "wan_exact" if c.model.prediction == "sample" else "wan"
  values = dict(num_steps=int(e.num_steps), shift=float(e.shift), sampler=e.sampler, guidance=float(e.guidance),
                grid=grid, **causal)
  if stage(c) == "dmd":  # the distilled student: its few re-noising steps per chunk
    if not o.teacher_forcing:
      raise ValueError("objective.teacher_forcing: stage 'dmd' distils the causal model: expected True (the causal "
                       "run's objective), got False")
    values.update(num_steps=int(c.distill.num_steps), sampler="renoise", guidance=0.0)
  return SampleSettings(**{**values, **overrides})
