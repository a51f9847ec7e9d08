"""models/dit.py against diffusers' `WanTransformer3DModel` (torch CPU) and closed-form references.

A tiny random diffusers model (2 heads x 12, ffn 32, 2 layers, text_dim 16, as diffusers' own tests)
is saved with `save_pretrained` and read back through `hydra0_jax.convert.load_pretrained`; our DiT must
reproduce its output for per-sample and per-frame timesteps (diffusers takes Wan2.2's per-token `[B, L]`
timesteps, built here from the per-frame ones), and its first block's output as a `features` entry.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax.convert import load_pretrained
from hydra0_jax.convert.diffusers_wan import num_parameters
from hydra0_jax.models import attention, configs, dit, kv_cache, masks

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

B, T, H, W, C, TEXT_LEN = 2, 3, 4, 6, 4, 8
TOKENS_PER_FRAME = (H // 2) * (W // 2)


def _diffusers_model():
  torch.manual_seed(0)
  model = diffusers.WanTransformer3DModel(
      patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=12, in_channels=C,
      out_channels=C, text_dim=16, freq_dim=256, ffn_dim=32, num_layers=2, cross_attn_norm=True,
      qk_norm="rms_norm_across_heads", eps=1e-6, rope_max_seq_len=32).eval()
  with torch.no_grad():  # non-trivial biases, norm weights and head, so a mis-mapped tensor shows
    for name, p in model.named_parameters():
      if name.endswith("bias") or "norm" in name:
        p.add_(0.1 * torch.randn_like(p))
    model.proj_out.weight.normal_(0.0, 0.1)
  return model


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
  model = _diffusers_model()
  path = tmp_path_factory.mktemp("wan_tiny")
  model.save_pretrained(path)
  config, params = load_pretrained(path, text_len=TEXT_LEN, dtype="float32", attention="xla")
  return model, config, params


def _inputs(seed=0):
  rng = np.random.default_rng(seed)
  latents = rng.standard_normal((B, T, H, W, C)).astype(np.float32)
  context = rng.standard_normal((B, TEXT_LEN - 2, 16)).astype(np.float32)
  return latents, context


def _reference(model, latents, timesteps, context):
  """diffusers' output, channels-last; context zero-padded to text_len as Wan's pipelines do."""
  padded = np.pad(context, ((0, 0), (0, TEXT_LEN - context.shape[1]), (0, 0)))
  t = np.repeat(timesteps, TOKENS_PER_FRAME, axis=1) if timesteps.ndim == 2 else timesteps
  with torch.no_grad():
    out = model(torch.from_numpy(latents).permute(0, 4, 1, 2, 3), torch.from_numpy(t),
                torch.from_numpy(padded), return_dict=False)[0]
  return out.permute(0, 2, 3, 4, 1).numpy()


def _rel(a, b):
  return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


@pytest.mark.parametrize("timesteps", [np.array([37.0, 802.0], np.float32),
                                       np.array([[0.0, 500.0, 999.0], [10.0, 250.0, 900.0]], np.float32)],
                         ids=["per_sample", "per_frame"])
def test_matches_diffusers(converted, timesteps):
  model, config, params = converted
  latents, context = _inputs()
  want = _reference(model, latents, timesteps, context)
  got = jax.jit(lambda p, x, t, c: dit.apply(config, p, x, t, c))(params, latents, timesteps, context)
  assert got.shape == (B, T, H, W, C) and got.dtype == jnp.float32
  assert _rel(got, want) < 1e-5


def test_features_shapes_and_values(converted):
  model, config, params = converted
  latents, context = _inputs(1)
  timesteps = np.array([100.0, 700.0], np.float32)
  captured = {}
  hook = model.blocks[0].register_forward_hook(lambda m, i, o: captured.setdefault("block0", o))
  try:
    _reference(model, latents, timesteps, context)
  finally:
    hook.remove()
  velocity, feats = dit.apply(config, params, latents, timesteps, context, features=(0, -1))
  grid = (B, T, H // 2, W // 2, config.dim)
  assert velocity.shape == (B, T, H, W, C)
  assert [f.shape for f in feats["blocks"]] == [grid, grid] and feats["final"].shape == grid
  want0 = captured["block0"].numpy().reshape(grid)  # diffusers tokens are (frame, row, col) too
  assert _rel(feats["blocks"][0], want0) < 1e-5
  np.testing.assert_array_equal(np.asarray(feats["blocks"][1]), np.asarray(feats["final"]))
  with pytest.raises(ValueError, match="features"):
    dit.apply(config, params, latents, timesteps, context, features=(2,))


def test_scanned_equals_unrolled(converted):
  _, config, params = converted
  latents, context = _inputs(2)
  t = np.array([[0.0, 300.0, 300.0], [999.0, 10.0, 500.0]], np.float32)
  scanned = dit.apply(config, params, latents, t, context)
  unrolled = dit.apply(dataclasses.replace(config, scan_layers=False), params, latents, t, context)
  np.testing.assert_allclose(np.asarray(unrolled), np.asarray(scanned), rtol=1e-6, atol=1e-6)


def test_remat_policies_same_output_and_gradients(converted):
  _, config, params = converted
  latents, context = _inputs(3)
  t = np.array([250.0, 600.0], np.float32)
  results = {}
  for policy in ("none", "full", "dots_saveable"):
    cfg = dataclasses.replace(config, remat=policy)
    loss = lambda p, cfg=cfg: jnp.mean(dit.apply(cfg, p, latents, t, context) ** 2)  # noqa: E731
    results[policy] = jax.jit(jax.value_and_grad(loss))(params)
  base_loss, base_grad = results["none"]
  assert float(jnp.abs(jax.tree.leaves(base_grad)[0]).max()) > 0  # gradients reach the blocks
  for policy in ("full", "dots_saveable"):
    loss, grad = results[policy]
    np.testing.assert_allclose(float(loss), float(base_loss), rtol=1e-6)
    for g, g0 in zip(jax.tree.leaves(grad), jax.tree.leaves(base_grad)):
      np.testing.assert_allclose(np.asarray(g), np.asarray(g0), rtol=1e-5, atol=1e-7)


def test_kv_cache_chunks_equal_block_causal_forward(converted):
  """The stacked cache threads through every layer: chunk-by-chunk equals one masked forward."""
  _, config, params = converted
  latents, context = _inputs(4)
  latents = latents[:, :2]  # two chunks of one latent frame
  t = np.array([400.0, 40.0], np.float32)
  mask = masks.BlockCausalMask(frames=2, tokens_per_frame=TOKENS_PER_FRAME, chunk_frames=1)
  full = dit.apply(config, params, latents, t, context, mask=mask)
  cache = dit.init_cache(config, B, tokens_per_frame=TOKENS_PER_FRAME, chunk_frames=1, max_frames=2)
  assert cache.k.shape == (config.num_layers, B, 2 * TOKENS_PER_FRAME, config.num_heads, config.head_dim)
  chunks = []
  for c in range(2):
    v, cache = dit.apply(config, params, latents[:, c:c + 1], t, context, cache=cache, cache_write=c)
    chunks.append(v)
  np.testing.assert_allclose(np.concatenate(chunks, axis=1), np.asarray(full), rtol=1e-5, atol=1e-5)


def test_per_frame_broadcast_and_condition_hooks(converted):
  """Equal per-frame t == per-sample t; zero hooks change nothing, non-zero ones do."""
  _, config, params = converted
  latents, context = _inputs(5)
  t = np.array([123.0, 654.0], np.float32)
  base = np.asarray(dit.apply(config, params, latents, t, context))
  per_frame = dit.apply(config, params, latents, np.repeat(t[:, None], T, axis=1), context)
  np.testing.assert_allclose(np.asarray(per_frame), base, rtol=1e-6, atol=1e-6)
  zeros_bias = np.zeros((B, T, config.dim), np.float32)  # per-frame bias with a per-sample t
  np.testing.assert_allclose(np.asarray(dit.apply(config, params, latents, t, context,
                                                  time_bias=zeros_bias)), base, rtol=1e-6, atol=1e-6)
  rng = np.random.default_rng(6)
  tokens = rng.standard_normal((B, T * TOKENS_PER_FRAME, config.dim)).astype(np.float32)
  for hook in (dict(side_tokens=tokens), dict(time_bias=rng.standard_normal((B, config.dim)))):
    changed = np.asarray(dit.apply(config, params, latents, t, context, **hook))
    assert np.abs(changed - base).max() > 1e-3 * np.abs(base).max(), hook.keys()
  with pytest.raises(ValueError, match="side_tokens"):
    dit.apply(config, params, latents, t, context, side_tokens=tokens[:, 1:])


def test_bad_inputs_name_the_field(converted):
  _, config, params = converted
  latents, context = _inputs()
  t = np.array([1.0, 2.0], np.float32)
  cases = [
      (dict(latents=latents[..., :3]), "latents.*C=4"),
      (dict(latents=latents[:, :, :3]), "height h = 3"),
      (dict(latents=latents[:, :, :, :5]), "width w = 5"),
      (dict(timesteps=np.ones((B, T + 1), np.float32)), "timesteps"),
      (dict(timesteps=np.ones((B + 1,), np.float32)), "timesteps"),
      (dict(context=context[..., :15]), "context.*text_dim=16"),
      (dict(context=np.zeros((B, TEXT_LEN + 1, 16), np.float32)), "context.*text_len"),
  ]
  for override, match in cases:
    args = dict(latents=latents, timesteps=t, context=context) | override
    with pytest.raises(ValueError, match=match):
      dit.apply(config, params, args["latents"], args["timesteps"], args["context"])
  with pytest.raises(ValueError, match="conditions.*motion"):
    dit.apply(config, params, latents, t, context, motion=latents)


def test_config_validation_and_experts():
  with pytest.raises(ValueError, match="remat"):
    dataclasses.replace(configs.CONFIGS["tiny"], remat="sometimes")
  with pytest.raises(ValueError, match="dim"):
    dataclasses.replace(configs.CONFIGS["tiny"], dim=25)
  a14b = configs.CONFIGS["wan2.2-i2v-a14b"]
  assert [configs.expert_for(a14b, t) for t in (999, 900, 899.5, 113)] == ["high", "high", "low", "low"]
  np.testing.assert_array_equal(np.asarray(configs.expert_index(a14b, jnp.array([950.0, 892.0]))), [0, 1])
  with pytest.raises(ValueError, match="experts"):
    configs.expert_for(configs.CONFIGS["wan2.1-1.3b"], 500)


def _count(cfg: configs.DiTConfig) -> int:
  """Closed form (notes motion_conditioning.md §3.1, plus biases, norms and embeddings)."""
  d, f, p = cfg.dim, cfg.ffn_dim, 4
  attn = 4 * (d * d + d) + 2 * d  # q, k, v, o with bias + RMSNorm of q and k (cross: k, v read the
  # context after the text embedding, so they are d x d too)
  block = 2 * attn + 2 * d + (d * f + f) + (f * d + d) + 6 * d  # + cross norm, FFN, modulation
  embed = (p * cfg.in_channels * d + d) + (cfg.freq_dim * d + d) + (d * d + d) + (d * 6 * d + 6 * d)
  embed += (cfg.text_dim * d + d) + (d * d + d)
  head = 2 * d + d * p * cfg.out_channels + p * cfg.out_channels
  return cfg.num_layers * block + embed + head


@pytest.mark.parametrize("name,low,high", [("wan2.1-1.3b", 1.3e9, 1.5e9), ("wan2.2-ti2v-5b", 4.9e9, 5.1e9),
                                           ("wan2.2-i2v-a14b", 14.0e9, 14.5e9), ("cosmos2.5-2b", 1.8e9, 2.1e9)])
def test_parameter_counts(name, low, high):
  cfg = configs.CONFIGS[name]
  abstract = dit.abstract_params(cfg)  # jax.eval_shape under nnx: no memory
  n = num_parameters(abstract)
  assert n == _count(cfg) and low < n < high
  blocks = num_parameters(abstract["blocks"])
  per_block = 8 * cfg.dim ** 2 + 2 * cfg.dim * cfg.ffn_dim  # the notes' formula (no biases)
  assert abs(blocks / cfg.num_layers / per_block - 1) < 1e-3


def test_logical_axes_metadata():
  names = {None, "embed", "mlp", "heads", "kv", "text_embed", "layers", "patch"}
  for path, var in nnx.to_flat_state(dit.abstract_params(configs.CONFIGS["wan2.2-ti2v-5b"])):
    axes = var.get_metadata()["out_sharding"]
    assert len(axes) == len(var.shape) and set(axes) <= names, (path, axes)
    assert (path[0] == "blocks") == (axes[0] == "layers"), (path, axes)
