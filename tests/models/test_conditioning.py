"""models/conditioning.py: the four motion / action adapters on the tiny DiT (float32).

Each adapter is the identity on the backbone at init and changes its output once its weights (or its
motion input, for the parameter-free I2V condition) are non-zero; layouts, the widened patch embedding
and the action pooling are checked against numpy constructions written from the paper's description.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hydra0_jax.data.actions import frame_actions, relative_ee_action
from hydra0_jax.models import conditioning as cond
from hydra0_jax.models import configs, dit, lora
from model_helpers import randomise

CONFIG = configs.CONFIGS["tiny"]  # 4 latent channels, dim 24, text_dim 16
B, T, H, W = 2, 3, 4, 6
_dit_apply = jax.jit(dit.apply, static_argnums=0)


def _path_filter(*parts):
  return lambda path, _: all(p in tuple(map(str, path)) for p in parts)


def _backbone(config=CONFIG, seed=0):
  # Wan zero-initialises the head; a random head makes the output depend on every input.
  return randomise(dit.init_params(config, jax.random.key(seed)), _path_filter("head", "proj"), seed + 1)


def _inputs(channels=4, seed=0):
  rng = np.random.default_rng(seed)
  latents = rng.standard_normal((B, T, H, W, channels)).astype(np.float32)
  context = rng.standard_normal((B, 5, 16)).astype(np.float32)
  motion = rng.standard_normal((B, T, H, W, channels)).astype(np.float32)
  gate = rng.uniform(0.0, 1.0, (B, T, H, W)).astype(np.float32)
  return latents, np.array([300.0, 800.0], np.float32), context, motion, gate


def _max_diff(a, b):
  return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def _np_patchify(x, patch):
  """Tokens in (frame, row, col) order, each the (pt, ph, pw, C) patch flattened (C fastest)."""
  b, t, h, w, c = x.shape
  pt, ph, pw = patch
  rows = []
  for f in range(t // pt):
    for i in range(h // ph):
      for j in range(w // pw):
        rows.append(x[:, f * pt:(f + 1) * pt, i * ph:(i + 1) * ph, j * pw:(j + 1) * pw].reshape(b, -1))
  return np.stack(rows, axis=1)


def test_side_input_identity_at_init_then_active():
  spec = cond.SideInput(channels=4)
  params = _backbone()
  latents, t, ctx, motion, gate = _inputs()
  adapter = cond.init_adapter(CONFIG, spec, jax.random.key(5))
  assert adapter["proj"]["kernel"].shape == (4 * 5, CONFIG.dim)  # 2x2 patch of C + 1 = 5 channels
  conditioned = jax.jit(functools.partial(cond.apply, CONFIG, spec))
  plain = _dit_apply(CONFIG, params, latents, t, ctx)
  at_init = conditioned(cond.with_adapter(params, adapter), latents, t, ctx, motion=(motion, gate))
  np.testing.assert_array_equal(np.asarray(at_init), np.asarray(plain))

  trained = randomise(adapter, nnx.Param, 6)
  out = conditioned(cond.with_adapter(params, trained), latents, t, ctx, motion=(motion, gate))
  assert _max_diff(out, plain) > 1e-3
  # The side tokens are the patchified [M | g] through the projection, in float64.
  tokens = cond.adapter_conditions(CONFIG, spec, trained, latents.shape, motion=(motion, gate))["side_tokens"]
  side = np.concatenate([motion, gate[..., None]], -1).astype(np.float64)
  kernel, bias = (np.asarray(trained["proj"][n][...], np.float64) for n in ("kernel", "bias"))
  np.testing.assert_allclose(np.asarray(tokens), _np_patchify(side, CONFIG.patch) @ kernel + bias,
                             rtol=1e-5, atol=1e-5)
  # ... and equal the DiT's own side_tokens hook.
  hooked = _dit_apply(CONFIG, params, latents, t, ctx, side_tokens=tokens)
  np.testing.assert_allclose(np.asarray(out), np.asarray(hooked), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("per_frame", [False, True])
def test_native_action_identity_at_init_then_active(per_frame):
  spec = cond.NativeAction(action_dim=20, hidden=32)  # two end effectors
  params = _backbone()
  latents, t, ctx, _, _ = _inputs()
  if per_frame:
    t = np.array([[0.0, 500.0, 500.0], [0.0, 900.0, 900.0]], np.float32)
  actions = np.random.default_rng(1).standard_normal((B, T, 20)).astype(np.float32)
  adapter = cond.init_adapter(CONFIG, spec, jax.random.key(7))
  conditioned = jax.jit(functools.partial(cond.apply, CONFIG, spec))
  plain = _dit_apply(CONFIG, params, latents, t, ctx)
  at_init = conditioned(cond.with_adapter(params, adapter), latents, t, ctx, latent_actions=actions)
  np.testing.assert_allclose(np.asarray(at_init), np.asarray(plain), rtol=0, atol=1e-6)

  trained = randomise(adapter, nnx.Param, 8)
  out = conditioned(cond.with_adapter(params, trained), latents, t, ctx, latent_actions=actions)
  assert _max_diff(out, plain) > 1e-3
  bias = cond.adapter_conditions(CONFIG, spec, trained, latents.shape, latent_actions=actions)["time_bias"]
  assert bias.shape == (B, T, CONFIG.dim)
  # Per latent frame: changing frame 2's action changes frame 2's bias only.
  moved = actions.copy()
  moved[:, 2] += 1.0
  bias2 = cond.adapter_conditions(CONFIG, spec, trained, latents.shape, latent_actions=moved)["time_bias"]
  assert _max_diff(bias[:, :2], bias2[:, :2]) == 0.0 and _max_diff(bias[:, 2], bias2[:, 2]) > 1e-4


def test_side_concat_widened_embedding_is_the_original_on_old_channels():
  spec = cond.SideConcat(channels=4)
  params = _backbone()
  wide_config, wide = cond.widen_for_side_concat(CONFIG, params, spec)
  assert wide_config == dataclasses.replace(CONFIG, in_channels=4 + 5)
  old_k, new_k = (np.asarray(p["patch_embedding"]["kernel"][...]) for p in (params, wide))
  grouped = new_k.reshape(4, 9, CONFIG.dim)  # (patch position, channel, D)
  np.testing.assert_array_equal(grouped[:, :4], old_k.reshape(4, 4, CONFIG.dim))
  np.testing.assert_array_equal(grouped[:, 4:], 0.0)
  assert wide["patch_embedding"]["kernel"].get_metadata()["out_sharding"] == ("patch", "embed")

  latents, t, ctx, motion, gate = _inputs()
  plain = _dit_apply(CONFIG, params, latents, t, ctx)
  conditioned = jax.jit(functools.partial(cond.apply, wide_config, spec))
  at_init = conditioned(wide, latents, t, ctx, motion=(motion, gate))
  np.testing.assert_allclose(np.asarray(at_init), np.asarray(plain), rtol=0, atol=1e-6)
  stacked = cond.side_concat_input(latents, motion, gate, channels=4)
  np.testing.assert_array_equal(np.asarray(stacked), np.concatenate([latents, motion, gate[..., None]], -1))

  # Training moves the new rows; then the side input reaches the output.
  trained_k = grouped.copy()
  trained_k[:, 4:] = np.random.default_rng(3).standard_normal((4, 5, CONFIG.dim)) * 0.2
  flat = dict(nnx.to_flat_state(wide))
  key = ("patch_embedding", "kernel")
  flat[key] = flat[key].replace(value=jnp.asarray(trained_k.reshape(36, CONFIG.dim)))
  out = conditioned(nnx.from_flat_state(list(flat.items())), latents, t, ctx, motion=(motion, gate))
  assert _max_diff(out, plain) > 1e-3


def _np_i2v(pristine, motion, gate, with_motion):
  """Wan's [mask 4 | latent C] written frame by frame (paper appendix "Wan2.2 Implementation")."""
  b, t, h, w, c = pristine.shape
  out = np.zeros((b, t, h, w, 4 + c), np.float64)
  for k in range(t):
    if k == 0:
      out[:, 0, ..., :4], out[:, 0, ..., 4:] = 1.0, pristine[:, 0]
    elif with_motion:
      for ch in range(4):
        out[:, k, ..., ch] = gate[:, k]
      out[:, k, ..., 4:] = motion[:, k] + (1.0 - gate[:, k, ..., None]) * pristine[:, k]
    else:
      out[:, k, ..., 4:] = pristine[:, k]
  return out


I2V_CONFIG = dataclasses.replace(CONFIG, in_channels=4 + 4 + 4, experts=("high", "low"), boundary=900.0)


def test_i2v_condition_layout_and_two_expert_routing():
  noisy, _, ctx, motion, gate = _inputs()
  pristine = np.random.default_rng(4).standard_normal((B, T, H, W, 4)).astype(np.float32)
  with_m = cond.i2v_motion_condition(pristine, motion, gate)
  np.testing.assert_allclose(np.asarray(with_m), _np_i2v(pristine, motion, gate, True), rtol=1e-6, atol=1e-6)
  native = cond.i2v_pristine_condition(pristine)
  np.testing.assert_array_equal(np.asarray(native), _np_i2v(pristine, motion, gate, False))
  # No tracks (M = 0, g = 0) is exactly the native condition.
  empty = cond.i2v_motion_condition(pristine, np.zeros_like(motion), np.zeros_like(gate))
  np.testing.assert_array_equal(np.asarray(empty), np.asarray(native))
  x = cond.i2v_input(noisy, with_m)
  assert x.shape[-1] == 12
  np.testing.assert_array_equal(np.asarray(x[..., :4]), noisy)  # [noise | mask | latent]

  conditions = cond.i2v_expert_conditions(I2V_CONFIG, pristine, motion, gate)
  assert cond.i2v_condition_for(I2V_CONFIG, 950.0, conditions) is conditions["high"]
  assert cond.i2v_condition_for(I2V_CONFIG, 500.0, conditions) is conditions["low"]
  params = {name: randomise(p, _path_filter("head", "proj"), seed) for seed, (name, p) in
            enumerate(dit.init_params(I2V_CONFIG, jax.random.key(2)).items())}
  experts = cond.i2v_two_expert(I2V_CONFIG, params, ctx, pristine, motion, gate)
  assert experts.boundary == 900.0
  t_high, t_low = np.full((B,), 950.0, np.float32), np.full((B,), 500.0, np.float32)
  want_high = _dit_apply(I2V_CONFIG, params["high"], cond.i2v_input(noisy, with_m), t_high, ctx)
  want_low = _dit_apply(I2V_CONFIG, params["low"], cond.i2v_input(noisy, native), t_low, ctx)
  np.testing.assert_allclose(np.asarray(experts.high(noisy, t_high)), np.asarray(want_high), atol=1e-6)
  np.testing.assert_allclose(np.asarray(experts.low(noisy, t_low)), np.asarray(want_low), atol=1e-6)
  # The motion condition changes the high-noise expert's output (its patch embedding sees it).
  pristine_high = _dit_apply(I2V_CONFIG, params["high"], cond.i2v_input(noisy, native), t_high, ctx)
  empty_high = _dit_apply(I2V_CONFIG, params["high"], cond.i2v_input(noisy, empty), t_high, ctx)
  np.testing.assert_array_equal(np.asarray(empty_high), np.asarray(pristine_high))
  assert _max_diff(want_high, pristine_high) > 1e-3


def test_action_pooling_and_per_frame_actions_vs_numpy():
  rng = np.random.default_rng(9)
  frames = 1 + 4 * 3
  pos = rng.standard_normal((frames, 2, 3))
  quat = rng.standard_normal((frames, 2, 4))
  quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
  grip = rng.uniform(0, 1, (frames, 2))
  per_frame = frame_actions(np.concatenate([pos, quat], -1), grip)
  assert per_frame.shape == (frames, 20)
  np.testing.assert_array_equal(per_frame[0], 0.0)
  ref = relative_ee_action(np.concatenate([pos, quat], -1), grip)  # [T-1, 2, 10]
  np.testing.assert_allclose(per_frame[1:], ref.reshape(frames - 1, 20), rtol=1e-6, atol=1e-6)
  single = frame_actions(np.concatenate([pos, quat], -1)[:, 0], grip[:, 0])
  np.testing.assert_allclose(single, per_frame[:, :10])

  batch = rng.standard_normal((2, frames, 20)).astype(np.float32)
  want = np.zeros((2, 4, 20))
  want[:, 0] = batch[:, 0]
  for k in range(1, 4):
    want[:, k] = np.mean(batch[:, 4 * k - 3:4 * k + 1].astype(np.float64), axis=1)
  np.testing.assert_allclose(np.asarray(cond.pool_actions(batch)), want, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(np.asarray(cond.pool_actions(per_frame))[0], 0.0)  # latent 0: zero action


def test_adapters_are_trainable_with_the_patch_embedding():
  params = cond.with_adapter(_backbone(), cond.init_adapter(CONFIG, cond.SideInput(4), jax.random.key(1)))
  opt, _ = lora.make_optimizer(params, optax.adam(1e-3))
  trainable, _ = opt.split(params)
  paths = {".".join(map(str, p)) for p, _ in nnx.to_flat_state(trainable)}
  assert paths == {"adapter.proj.kernel", "adapter.proj.bias", "patch_embedding.kernel",
                   "patch_embedding.bias"}
  backbone, adapter = cond.split_adapter(params)
  assert adapter is not None and cond.ADAPTER_KEY not in backbone


def test_bad_shapes_name_the_field():
  params = _backbone()
  latents, t, ctx, motion, gate = _inputs()
  side = cond.with_adapter(params, cond.init_adapter(CONFIG, cond.SideInput(4), jax.random.key(0)))
  with pytest.raises(ValueError, match="motion_feature"):
    cond.apply(CONFIG, cond.SideInput(4), side, latents, t, ctx, motion=(motion[..., :3], gate))
  with pytest.raises(ValueError, match="gate"):
    cond.apply(CONFIG, cond.SideInput(4), side, latents, t, ctx, motion=(motion, gate[:, :2]))
  with pytest.raises(ValueError, match="motion"):
    cond.apply(CONFIG, cond.SideInput(4), side, latents, t, ctx)
  act = cond.with_adapter(params, cond.init_adapter(CONFIG, cond.NativeAction(10, 8), jax.random.key(0)))
  with pytest.raises(ValueError, match="latent_actions"):
    cond.apply(CONFIG, cond.NativeAction(10, 8), act, latents, t, ctx, latent_actions=np.zeros((B, T, 7)))
  with pytest.raises(ValueError, match="params"):
    cond.apply(CONFIG, cond.NativeAction(10, 8), params, latents, t, ctx, latent_actions=np.zeros((B, T, 10)))
  with pytest.raises(ValueError, match="NativeAction.hidden"):
    cond.init_adapter(CONFIG, cond.NativeAction(10, 0), jax.random.key(0))
  with pytest.raises(ValueError, match="actions"):
    cond.pool_actions(np.zeros((6, 10)))
  with pytest.raises(ValueError, match=r"params\.patch_embedding\.kernel"):
    cond.widen_patch_embedding(dataclasses.replace(CONFIG, in_channels=5), params, 5)
  with pytest.raises(ValueError, match="condition"):
    cond.i2v_input(latents, np.zeros((B, T, H, W - 2, 8)))
  with pytest.raises(ValueError, match="pristine"):
    cond.i2v_motion_condition(np.zeros((T, H, W, 4)), motion, gate)
  with pytest.raises(ValueError, match="config.experts"):
    cond.i2v_expert_conditions(CONFIG, latents, motion, gate)
