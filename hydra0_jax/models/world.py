"""The action-flow world model: backbone + condition adapter + LoRA, as one spec and pure functions.

Paper §2.2 ("Action-Flow-Conditioned Video Prediction"): a pretrained video DiT predicts the velocity of
the noisy video latents given the text, the first frame and the motion condition C_motion = (M, g),
which the tracks build from first-frame latent features (appendix "Motion-Feature Aggregation"; architecture.md
§1.3-1.5). `WorldModel` names the pieces (the DiT config, which of the adapters of
`models/conditioning.py` carries the condition, the LoRA, the splat settings); the functions here are
what training, sampling and the rollout share:

- `init_params(model, key, backbone=None)`: one `nnx.State` = backbone (fresh or pretrained, widened
  for side concat) + LoRA + adapter parameters; at init the model equals the backbone (B = 0 LoRA,
  zero-initialised adapters).
- `motion(model, first_latent, latent_tracks, latent_visible)`: C_motion for a batch (the splat of
  `flow/motion.py`, vmapped).
- `velocity(model, params, noisy, timesteps, context, cond)`: the conditioned DiT.
- `frame_timesteps(model, sigma)`: the per-latent-frame timesteps with the first frame as clean context.

The world action model (§2.4) adds readout heads (`WorldModel.heads`, models/action_heads.py) under the
key "action_heads" of the same state; `velocity` leaves them out of the DiT, `final_features` returns the
final token embeddings of clean latents that they read.

First frame. For the "none", "side_input", "side_concat" and "native_action" conditions the first latent
frame is the observed image, kept clean in the input with timestep 0 (Wan2.2 TI2V-5B's and Cosmos'
image conditioning): the loss skips it and the sampler pins it (`pins_first_frame`). The "i2v" condition
(Wan2.2 I2V-A14B) instead feeds the image through its 20 extra channels and denoises every frame; its
pristine latent is the codec's encoding of [image, zero frames] (`codec.pristine`), which the callers that hold
the codec put in the batch ("pristine"); `conditions` falls back to the first latent then zeros, exact only
for the linear codecs.

Two experts (Wan2.2 I2V-A14B: `backbone.experts == ("high", "low")`, t >= `backbone.boundary` -> high; paper
appendix "Wan2.2 Implementation"). `WorldModel.expert` names the one a model is: "high" gets the motion
condition, "low" the pristine one (restored at the switch); that model trains on its timestep range
(`expert_t_range`) with one parameter tree. `expert=None` is the sampling model of both: its parameters are
`{"high": tree, "low": tree}` and `rollout.py` routes each denoising step to one of them (`expert_model`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.flow import motion as motion_lib
from hydra0_jax.flow import warp as warp_lib
from hydra0_jax.models import action_heads, conditioning, configs, dit, lora

CONDITIONS = ("none", "side_input", "side_concat", "i2v", "native_action")
PREDICTIONS = ("velocity", "sample")  # what the network outputs: v = eps - Z_0 (Wan), or the clean sample
TARGETS = ("latents", "change")  # what is diffused: the latents, or their change from the first latent frame
PRIORS = ("none", "warp", "pixel_warp")  # what a sample-predicting network's output is added to


@dataclasses.dataclass(frozen=True)
class WorldModel:
  """Static description of a world model (hashable, so it can be a static jit argument).

  backbone: the DiT as pretrained (in_channels = latent channels, or latent + 20 for i2v).
  condition: one of `CONDITIONS` (the paper's adapters and the native-action baseline).
  latent_channels: C of the codec's latents (M has C channels).
  lora_spec: None for full fine-tuning of the `trainable` set (or of everything, `trainable=(".*",)`).
  trainable: regexes of trained non-LoRA parameters (default: patch embedding and adapters, §2.2).
  action_dim: width of the native action (10 per end effector; padded to the widest embodiment).
  beta, top_k, splat_impl: the splat (appendix "Motion-Feature Aggregation"; architecture.md §1.3).
  target: "latents" (Wan, the paper) diffuses Z; "change" diffuses Y with Y_0 = Z_0 and Y_k = Z_k - Z_0 for
    k >= 1 (the prior of the noise path is then centred on the first frame held still).
  prediction: "velocity" (Wan, the paper): the network outputs v; "sample": it outputs the clean Y_0-hat
    and v = (Y_t - Y_0-hat) / max(sigma, min_sigma) (x-prediction under the same v-loss). With a zero-
    initialised head, ("sample", "change") makes a fresh model predict the first frame held still, so a
    model trained from scratch only has to learn the motion (docs/architecture.md "Recipe for small models
    from scratch"). Pretrained Wan backbones keep the defaults.
  prior: "none", or a flow-implied change (with "change" and "sample", for the motion conditions) that the
    network's predicted change is added to, so a fresh model already moves what the flow moves and training
    learns the rest (disocclusion, objects, appearance): "warp" carries the first frame's latent features along
    the tracks (`flow.motion.warp_prior`; right for latents that translate with the image), "pixel_warp" moves
    the first frame's pixels along them and encodes the result with `warp_codec` (`flow.warp`; the built-in DCT
    codec's latents do not translate with sub-block motion, so it needs this one). Not the paper's: a recipe
    for small models trained from scratch.
  warp_codec: the weight-free linear codec of "pixel_warp" (the training codec; a static, hashable value), else
    None.
  still_detail_tau: for target "change" through a linear codec, keep the observed first frame's detail only
    where a latent cell's change from frame 0 is small (`rollout.decode`); 0 keeps it everywhere.
  warp_erase: with "pixel_warp", also replace what the flow vacated (where the robot was at frame 0 and no
    track is now) by a smooth estimate of the background (`flow.warp`, erase).
  heads: the world action model's action and state heads (paper §2.4, models/action_heads.py), or None;
    their parameters are trainable besides `trainable` and LoRA.
  expert: for a two-expert backbone (module docstring), the expert this model is ("high" or "low"), or None for
    the sampling model of both; None for a single-expert backbone.
  """
  backbone: configs.DiTConfig
  condition: str = "side_input"
  latent_channels: int = 16
  lora_spec: lora.LoRASpec | None = lora.BACKBONE
  trainable: tuple[str, ...] = lora.DEFAULT_TRAINABLE
  action_dim: int = 2 * conditioning.ACTION_DIM
  beta: float = 220.0
  top_k: int = 2
  splat_impl: str = "scatter"
  temporal_stride: int = 4
  target: str = "latents"
  prediction: str = "velocity"
  min_sigma: float = 0.05
  prior: str = "none"
  warp_codec: object = None
  warp_erase: bool = False
  still_detail_tau: float = 0.0
  heads: action_heads.HeadsSpec | None = None
  expert: str | None = None

  def __post_init__(self):
    if self.condition not in CONDITIONS:
      raise ValueError(f"WorldModel.condition: expected one of {CONDITIONS}, got {self.condition!r}")
    if self.target not in TARGETS:
      raise ValueError(f"WorldModel.target: expected one of {TARGETS}, got {self.target!r}")
    if self.prediction not in PREDICTIONS:
      raise ValueError(f"WorldModel.prediction: expected one of {PREDICTIONS}, got {self.prediction!r}")
    if self.prior not in PRIORS:
      raise ValueError(f"WorldModel.prior: expected one of {PRIORS}, got {self.prior!r}")
    if self.prior != "none" and (self.target, self.prediction) != ("change", "sample"):
      raise ValueError(f"WorldModel.prior: {self.prior!r} needs target='change' and prediction='sample', got target="
                       f"{self.target!r}, prediction={self.prediction!r}")
    if self.prior != "none" and self.condition not in ("side_input", "side_concat"):
      raise ValueError(f"WorldModel.prior: {self.prior!r} needs the action flow of condition 'side_input' or "
                       f"'side_concat', got {self.condition!r}")
    if (self.prior == "pixel_warp") != (self.warp_codec is not None):
      raise ValueError(f"WorldModel.warp_codec: expected a weight-free linear codec for prior 'pixel_warp' and None "
                       f"otherwise, got {self.warp_codec!r} with prior {self.prior!r}")
    if not float(self.still_detail_tau) >= 0.0:
      raise ValueError(f"WorldModel.still_detail_tau: expected a value >= 0 (0: the first frame's detail everywhere), "
                       f"got {self.still_detail_tau!r}")
    if self.warp_erase and self.prior != "pixel_warp":
      raise ValueError(f"WorldModel.warp_erase: expected prior 'pixel_warp' (it erases in pixels), got {self.prior!r}; "
                       f"with another prior set model.warp_erase = False (configs/demo.py turns it on)")
    if self.warp_codec is not None and (not getattr(self.warp_codec, "linear", False)
                                        or jax.tree_util.tree_leaves(self.warp_codec)):
      raise ValueError(f"WorldModel.warp_codec: expected a weight-free linear codec (DCT, pixel shuffle: it encodes "
                       f"inside every condition), got {type(self.warp_codec).__name__}")
    if not 0.0 < float(self.min_sigma) <= 1.0:
      raise ValueError(f"WorldModel.min_sigma: expected a value in (0, 1], got {self.min_sigma!r}")
    object.__setattr__(self, "trainable", tuple(self.trainable))
    want = self.latent_channels + (conditioning.I2V_MASK_CHANNELS + self.latent_channels
                                   if self.condition == "i2v" else 0)
    if self.backbone.in_channels != want:
      raise ValueError(f"WorldModel.backbone.in_channels: expected {want} for condition {self.condition!r} "
                       f"with latent_channels={self.latent_channels}, got {self.backbone.in_channels}")
    if self.backbone.out_channels != self.latent_channels:
      raise ValueError(f"WorldModel.backbone.out_channels: expected latent_channels={self.latent_channels}, "
                       f"got {self.backbone.out_channels}")
    experts = self.backbone.experts
    if experts and (self.condition != "i2v" or self.heads is not None):
      raise ValueError(f"WorldModel.backbone: a two-expert backbone (Wan2.2 I2V-A14B) takes condition 'i2v' and no "
                       f"heads, got {self.condition!r} and heads {self.heads}")
    if self.expert is not None and self.expert not in experts:
      raise ValueError(f"WorldModel.expert: expected None or one of the backbone's experts {experts}, got "
                       f"{self.expert!r}")
    if self.heads is not None and (self.heads.slots != self.temporal_stride or self.backbone.patch[0] != 1):
      raise ValueError(f"WorldModel.heads: expected slots = temporal_stride = {self.temporal_stride} and a "
                       f"temporal patch of 1 (one readout per latent frame), got slots {self.heads.slots}, patch "
                       f"{self.backbone.patch}")

  @property
  def adapter(self):
    """The adapter spec of `models/conditioning.py` (None for "none" and "i2v")."""
    return {"side_input": conditioning.SideInput(self.latent_channels),
            "side_concat": conditioning.SideConcat(self.latent_channels),
            "native_action": conditioning.NativeAction(self.action_dim)}.get(self.condition)

  @property
  def single_backbone(self) -> configs.DiTConfig:
    """One expert's architecture: the backbone without its expert routing (the same for both experts)."""
    if not self.backbone.experts:
      return self.backbone
    return dataclasses.replace(self.backbone, experts=(), boundary=None)

  @property
  def dit_config(self) -> configs.DiTConfig:
    """The config `dit.apply` runs (one expert's), widened by C + 1 input channels for side concat."""
    if self.condition != "side_concat":
      return self.single_backbone
    return dataclasses.replace(self.backbone, in_channels=self.backbone.in_channels + self.latent_channels + 1)

  @property
  def two_expert(self) -> bool:
    """The sampling model of both experts (parameters `{"high": ..., "low": ...}`, `rollout.py` routes)."""
    return bool(self.backbone.experts) and self.expert is None

  @property
  def restores_pristine(self) -> bool:
    """The low-noise expert: Wan's pristine I2V condition instead of the motion one (paper appendix
    "Wan2.2 Implementation": the pristine condition is restored at the expert switch)."""
    return bool(self.backbone.experts) and self.expert == self.backbone.experts[1]

  def expert_model(self, name: str) -> WorldModel:
    """The model of one expert of a two-expert backbone (`expert = name`)."""
    if name not in self.backbone.experts:
      raise ValueError(f"expert: expected one of the backbone's experts {self.backbone.experts}, got {name!r}")
    return dataclasses.replace(self, expert=name)

  @property
  def expert_t_range(self) -> tuple[float, float] | None:
    """The timesteps this expert denoises: [boundary, 1000] for "high", [0, boundary] for "low"; None for a
    single-expert model (and the sampling model of both)."""
    if self.expert is None:
      return None
    boundary = float(self.backbone.boundary)
    return (boundary, 1000.0) if self.expert == self.backbone.experts[0] else (0.0, boundary)

  @property
  def pins_first_frame(self) -> bool:
    return self.condition != "i2v"

  @property
  def uses_motion(self) -> bool:
    return self.condition in ("side_input", "side_concat", "i2v") and not self.restores_pristine


def init_params(model: WorldModel, key: jax.Array, backbone: nnx.State | None = None) -> nnx.State:
  """Backbone (fresh from `key`, or the given pretrained state) + LoRA + adapter, in one state.

  Traceable, so `jax.jit(..., out_shardings=...)` creates the parameters straight into their shardings.
  The sampling model of two experts (`two_expert`): `{"high": ..., "low": ...}`, each expert's own (with its
  LoRA; `backbone` then holds one pretrained tree per expert).
  """
  if model.two_expert:
    if backbone is not None and set(backbone) != set(model.backbone.experts):
      raise ValueError(f"backbone: expected one tree per expert {model.backbone.experts}, got {sorted(backbone)}")
    return nnx.State({name: init_params(model.expert_model(name), jax.random.fold_in(key, i),
                                        None if backbone is None else backbone[name])
                      for i, name in enumerate(model.backbone.experts)})
  k_backbone, k_lora, k_adapter = jax.random.split(key, 3)
  params = dit.init_params(model.single_backbone, k_backbone) if backbone is None else backbone
  if model.condition == "side_concat":
    _, params = conditioning.widen_for_side_concat(model.backbone, params, model.adapter)
  if model.lora_spec is not None:
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: dit.DiT(model.dit_config, rngs=nnx.Rngs(0))))
    module = nnx.merge(graphdef, params)
    spec = model.lora_spec
    lora.apply_lora(module, rank=spec.rank, alpha=spec.alpha, targets=spec.targets,
                    rngs=nnx.Rngs(params=k_lora))
    params = nnx.state(module)
  if model.adapter is not None and model.condition != "side_concat":
    params = conditioning.with_adapter(params, conditioning.init_adapter(model.dit_config, model.adapter,
                                                                         k_adapter))
  if model.heads is not None:
    k_heads = jax.random.fold_in(key, 3)  # not a fourth split: the other parts keep their keys
    heads = action_heads.init_heads(model.heads, model.backbone.dim, k_heads, param_dtype=model.backbone.param_dtype)
    params = nnx.State({**params, action_heads.HEADS_KEY: heads})
  return params


def trainable_filter(model: WorldModel):
  """The nnx filter of the trained parameters: LoRA factors + `model.trainable` paths (+ the heads)."""
  heads = (rf"^{action_heads.HEADS_KEY}\.",) if model.heads is not None else ()
  return lora.trainable_filter(model.trainable + heads)


def motion(model: WorldModel, first_latent, latent_tracks, latent_visible):
  """C_motion = (M[B, K, h, w, C], g[B, K, h, w]) from the clean first latent frame `[B, h, w, C]` and
  latent-frame tracks `[B, K, N, 2]` (normalised, `pool_to_latent`) with `latent_visible[B, K, N]`."""
  fn = lambda z, x, v: motion_lib.propagate(z, x, v, beta=model.beta, top_k=model.top_k,  # noqa: E731
                                             impl=model.splat_impl)
  m, g = jax.vmap(fn)(jnp.asarray(first_latent, jnp.float32), latent_tracks, latent_visible)
  return m, g


def frame_timesteps(model: WorldModel, t) -> jax.Array:
  """Per-frame timesteps `t[B, K]` with frame 0 set to 0 when the model pins it (the first latent frame
  is then clean context, seen at timestep 0)."""
  t = jnp.asarray(t, jnp.float32)
  if not model.pins_first_frame:
    return t
  return t.at[:, 0].set(0.0)


def pristine_condition(first_latent, num_frames: int) -> jax.Array:
  """The I2V pristine latent `[B, K, h, w, C]` of a linear codec: the first frame's latent, zeros after it (a
  zero block encodes to zero). A Wan VAE's differs: `codec.pristine` encodes [image, zero frames]."""
  first = jnp.asarray(first_latent, jnp.float32)[:, None]
  return jnp.concatenate([first, jnp.zeros((first.shape[0], num_frames - 1) + first.shape[2:], first.dtype)],
                         axis=1)


def to_model_space(model: WorldModel, latents) -> jax.Array:
  """The diffused variable Y of clean latents `[B, K, h, w, C]` (module docstring of `WorldModel.target`):
  the latents themselves, or frame 0 followed by each later frame's change from it."""
  z = jnp.asarray(latents, jnp.float32)
  if model.target == "latents":
    return z
  return jnp.concatenate([z[:, :1], z[:, 1:] - z[:, :1]], axis=1)


def from_model_space(model: WorldModel, y) -> jax.Array:
  """The inverse of `to_model_space` on a whole window (frame 0 of `y` is the first latent frame)."""
  y = jnp.asarray(y, jnp.float32)
  if model.target == "latents":
    return y
  return jnp.concatenate([y[:, :1], y[:, 1:] + y[:, :1]], axis=1)


def _sample_to_velocity(model: WorldModel, sample, noisy, timesteps) -> jax.Array:
  """v = (Y_t - Y_0-hat) / sigma for a network that predicts the clean sample, sigma = t / 1000 per sample or
  per frame, floored at `min_sigma` (frames at sigma = 0 are pinned context that no loss or step uses)."""
  sigma = jnp.asarray(timesteps, jnp.float32) / 1000.0
  sigma = sigma.reshape(sigma.shape + (1,) * (jnp.ndim(noisy) - sigma.ndim))
  return (jnp.asarray(noisy, jnp.float32) - sample.astype(jnp.float32)) / jnp.maximum(sigma, model.min_sigma)


def velocity(model: WorldModel, params: nnx.State, noisy, timesteps, context, cond: Mapping[str, jax.Array],
             **dit_kwargs) -> jax.Array:
  """The conditioned DiT: `v[B, K, h, w, C]` for `noisy[B, K, h, w, C]` at `timesteps[B]` or `[B, K]`
  (a `(v, cache)` pair when a KV cache is passed), in model space (`to_model_space`). Pass `noisy` in
  float32: the network sees it in its compute dtype, the sample-to-velocity conversion in full precision.

  cond: "motion" (M, g) for the motion conditions ((0, 0) means no tracks: mode "none"), "pristine"
  `[B, K, h, w, C]` for i2v, "latent_actions" `[B, K, action_dim]` for the native-action baseline. For
  i2v, "i2v_condition" `[B, K, h, w, 4 + C]` (`window_condition`), when given, replaces motion + pristine: a
  chunk of a window (the causal rollout) slices the window's condition, whose frame 0 differs from the
  other frames. One expert's model and parameters: the two-expert sampling model is routed per step by
  `rollout.py` (`expert_model`, `params[name]`).
  """
  if model.two_expert:
    raise ValueError(f"model.expert: the velocity of one expert: expected model.expert_model(name) with "
                     f"params[name] for name in {model.backbone.experts} (t >= {model.backbone.boundary}: "
                     f"{model.backbone.experts[0]!r}), got the sampling model of both (expert None)")
  params, _ = action_heads.split_heads(params)  # the world action model's heads read features, not the DiT's input
  out = _network(model, params, jnp.asarray(noisy).astype(model.dit_config.compute_dtype), timesteps, context,
                 cond, **dit_kwargs)
  if model.prediction == "velocity":
    return out
  prior = _need(cond, "prior", f"{model.prior} prior") if model.prior != "none" else None

  def to_v(sample):
    return _sample_to_velocity(model, sample if prior is None else sample + prior, noisy, timesteps)

  if isinstance(out, tuple):  # (output, cache) of a cached call
    return (to_v(out[0]),) + tuple(out[1:])
  return to_v(out)


def final_features(model: WorldModel, params: nnx.State, clean, context, cond: Mapping[str, jax.Array],
                   **dit_kwargs) -> jax.Array:
  """The final DiT token embeddings `[B, K, h', w', D]` (before the output head) of clean model-space latents
  `clean[B, K, h, w, C]` (`to_model_space`), every frame at timestep 0: what the world action model's heads
  read (paper §2.4). dit_kwargs: e.g. the block-causal `mask` of a causal model (its recache view)."""
  params, _ = action_heads.split_heads(params)
  clean = jnp.asarray(clean).astype(model.dit_config.compute_dtype)
  t = jnp.zeros(clean.shape[:2], jnp.float32)
  _, feats = _network(model, params, clean, t, context, cond, features=(-1,), **dit_kwargs)
  return feats["final"]


def _network(model: WorldModel, params: nnx.State, noisy, timesteps, context, cond, **dit_kwargs):
  """The network's raw output (the velocity or the clean sample, by `model.prediction`)."""
  c = model.condition
  if c == "none":
    return dit.apply(model.dit_config, params, noisy, timesteps, context, **dit_kwargs)
  if c == "native_action":
    return conditioning.apply(model.dit_config, model.adapter, params, noisy, timesteps, context,
                              latent_actions=_need(cond, "latent_actions", c), **dit_kwargs)
  if c == "i2v":
    condition = cond.get("i2v_condition")
    if condition is None:  # frame 0 of `noisy` is the window's first frame
      condition = _i2v_condition(model, cond)
    return dit.apply(model.dit_config, params, conditioning.i2v_input(noisy, condition), timesteps, context,
                     **dit_kwargs)
  return conditioning.apply(model.dit_config, model.adapter, params, noisy, timesteps, context,
                            motion=_need(cond, "motion", c), **dit_kwargs)


def window_condition(model: WorldModel, cond: Mapping[str, jax.Array]) -> Mapping[str, jax.Array]:
  """`cond` ready to be sliced or repeated along frames: for i2v the condition built over the whole window
  ("i2v_condition"; its frame 0 differs from the rest); the other conditions are per frame already."""
  if model.condition != "i2v" or "i2v_condition" in cond:
    return cond
  return {"i2v_condition": _i2v_condition(model, cond)}


def _i2v_condition(model: WorldModel, cond: Mapping[str, jax.Array]) -> jax.Array:
  """`[mask 4 | latent C]` over the window: the motion condition, or the pristine one for the low-noise expert
  (`restores_pristine`)."""
  pristine = _need(cond, "pristine", "i2v")
  if model.restores_pristine:
    return conditioning.i2v_pristine_condition(pristine)
  return conditioning.i2v_motion_condition(pristine, *_need(cond, "motion", "i2v"))


def _need(cond: Mapping[str, jax.Array], name: str, condition: str):
  if name not in cond or cond[name] is None:
    raise ValueError(f"cond: the {condition!r} condition needs {name!r}, got keys {sorted(cond)}")
  return cond[name]


def conditions(model: WorldModel, x0, batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """The `cond` of `velocity` from clean latents `x0[B, K, h, w, C]` and a batch's `latent_tracks`,
  `latent_visible` (motion conditions) or `actions[B, T, A]` (native action, pooled to latent frames). i2v:
  the batch's "pristine" `[B, K, h, w, C]` (`codec.pristine`), else `pristine_condition` of x0 (linear codecs)."""
  cond = {}
  if model.uses_motion:
    cond["motion"] = motion(model, x0[:, 0], batch["latent_tracks"], batch["latent_visible"])
  if model.prior == "warp":
    cond["prior"] = motion_lib.warp_prior(cond["motion"], x0[:, 0])
  elif model.prior == "pixel_warp":
    cond["prior"] = warp_lib.pixel_warp_prior(model.warp_codec, x0[:, 0], batch["latent_tracks"],
                                              batch["latent_visible"], beta=model.beta, top_k=model.top_k,
                                              impl=model.splat_impl, erase=model.warp_erase)
  if model.condition == "i2v":
    pristine = batch.get("pristine")
    if pristine is None:
      pristine = pristine_condition(x0[:, 0], x0.shape[1])
    elif jnp.shape(pristine) != jnp.shape(x0):
      raise ValueError(f"batch.pristine: expected the latents' shape {jnp.shape(x0)}, got {jnp.shape(pristine)}")
    cond["pristine"] = jnp.asarray(pristine, jnp.float32)
  if model.condition == "native_action":
    actions = jnp.asarray(batch["actions"], jnp.float32)
    if actions.shape[-1] != model.action_dim:
      raise ValueError(f"actions: expected [B, T, action_dim={model.action_dim}], got {actions.shape}")
    cond["latent_actions"] = conditioning.pool_actions(actions, model.temporal_stride)
  return cond


def count_params(params) -> int:
  return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(params)))
