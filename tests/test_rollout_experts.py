"""Two-expert (Wan2.2 I2V-A14B) sampling of the world model (models/world.py `WorldModel.expert`, rollout.py
`velocity_fn`; paper appendix "Wan2.2 Implementation"): steps with t >= boundary run the high-noise expert's
parameters on the motion condition, the rest the low-noise expert's on the pristine condition, each checked
against `dit.apply` on a condition built by hand; a whole rollout equals a hand-written two-phase Euler loop;
the trainer's `model.expert` picks one expert and its timestep range; the causal rollout refuses two experts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax import rollout as rollout_lib
from hydra0_jax.diffusion import schedule
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import conditioning, configs, dit, world
from hydra0_jax.train import config as config_lib

C, B, K, SIZE = 4, 2, 3, 16  # DCT latents of 4 channels, 4 x 4 cells of 16 x 16 frames, 9 frames
CODEC = codec_lib.DCTCodec(spatial_stride=4, channels=C)
BACKBONE = configs.DiTConfig(in_channels=2 * C + conditioning.I2V_MASK_CHANNELS, out_channels=C, dim=16, ffn_dim=32,
                             num_heads=2, num_layers=1, text_dim=8, text_len=4, dtype="float32", attention="xla",
                             experts=("high", "low"), boundary=900.0)
MODEL = world.WorldModel(BACKBONE, condition="i2v", latent_channels=C, lora_spec=None)
# One compile for every by-hand call (XLA's backend optimisation level 0: the same numerics, faster CPU compiles).
_APPLY = jax.jit(lambda p, x, t, ctx: dit.apply(MODEL.single_backbone, p, x, t, ctx),
                 compiler_options={"xla_backend_optimization_level": 0})


def _randomise(params, seed):
  """Every parameter perturbed (the zero-initialised output head becomes live), differently per expert."""
  flat = nnx.to_flat_state(params)
  rng = np.random.default_rng(seed)
  return nnx.from_flat_state([(p, v.replace(v.get_value() + 0.3 * rng.standard_normal(v.shape).astype(np.float32)))
                              for p, v in flat])


@pytest.fixture(scope="module")
def setup():
  init = jax.jit(lambda k: world.init_params(MODEL, k))(jax.random.key(0))
  assert sorted(init) == ["high", "low"]
  params = {name: _randomise(init[name], seed) for seed, name in enumerate(("high", "low"))}
  rng = np.random.default_rng(1)
  frames = rng.uniform(-1, 1, (B, SIZE, SIZE, 3)).astype(np.float32)
  tracks = rng.uniform(2, SIZE - 2, (B, 1 + 4 * (K - 1), 6, 2)).astype(np.float32)
  visible = np.ones(tracks.shape[:3], bool)
  context = rng.standard_normal((B, 4, 8)).astype(np.float32)
  # A pristine latent whose later frames are not zero (as a Wan VAE's): the two conditions differ everywhere.
  pristine = rng.standard_normal((B, K, 4, 4, C)).astype(np.float32)
  first = CODEC.encode(frames[:, None])[:, 0]
  cond = rollout_lib.latent_condition(MODEL, first, tracks, visible, width=SIZE, height=SIZE, num_frames=K,
                                      pristine=pristine)
  return dict(params=params, frames=frames, tracks=tracks, visible=visible, context=context, pristine=pristine,
              first=first, cond=cond)


def _by_hand(s, name, x, t, context=None):
  """One expert's velocity from `dit.apply` with its condition built here: motion for high, pristine for low."""
  m, g = s["cond"]["motion"]
  condition = (conditioning.i2v_motion_condition(s["pristine"], m, g) if name == "high"
               else conditioning.i2v_pristine_condition(s["pristine"]))
  ctx = s["context"] if context is None else context
  return _APPLY(s["params"][name], conditioning.i2v_input(x, condition), t, ctx)


def test_each_step_routes_to_its_expert_and_condition(setup):
  s = setup
  fn = rollout_lib.velocity_fn(MODEL, rollout_lib.SampleSettings(), s["params"], s["context"], s["cond"])
  assert fn.boundary == 900.0
  x = np.random.default_rng(2).standard_normal((B, K, 4, 4, C)).astype(np.float32)
  t_high, t_low = np.full((B,), 950.0, np.float32), np.full((B,), 500.0, np.float32)
  high, low = fn.high(x, t_high), fn.low(x, t_low)
  np.testing.assert_allclose(np.asarray(high), np.asarray(_by_hand(s, "high", x, t_high)), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(low), np.asarray(_by_hand(s, "low", x, t_low)), rtol=1e-5, atol=1e-5)
  # Not vacuous: the other expert's parameters, or the other condition, give another velocity.
  other_params = _APPLY(s["params"]["low"], conditioning.i2v_input(
      x, conditioning.i2v_motion_condition(s["pristine"], *s["cond"]["motion"])), t_high, s["context"])
  other_cond = _APPLY(s["params"]["high"], conditioning.i2v_input(
      x, conditioning.i2v_pristine_condition(s["pristine"])), t_high, s["context"])
  assert float(jnp.abs(high - other_params).max()) > 1e-2 and float(jnp.abs(high - other_cond).max()) > 1e-2
  # Guidance applies to each expert with its own condition.
  guided = rollout_lib.velocity_fn(MODEL, rollout_lib.SampleSettings(guidance=3.5), s["params"], s["context"],
                                   s["cond"])
  uncond = _by_hand(s, "low", x, t_low, context=np.zeros_like(s["context"]))
  np.testing.assert_allclose(np.asarray(guided.low(x, t_low)), np.asarray(uncond + 3.5 * (low - uncond)),
                             rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="the sampling model of both"):
    world.velocity(MODEL, s["params"], x, t_high, s["context"], s["cond"])
  with pytest.raises(ValueError, match="one tree per expert"):
    rollout_lib.velocity_fn(MODEL, rollout_lib.SampleSettings(), {"high": s["params"]["high"]}, s["context"],
                            s["cond"])


def test_rollout_equals_a_hand_written_two_phase_euler_loop(setup):
  s = setup
  settings = rollout_lib.SampleSettings(num_steps=6, sampler="euler")
  key = jax.random.key(7)
  video = rollout_lib.make_rollout(MODEL, CODEC, settings)(s["params"], s["frames"], s["tracks"], s["visible"],
                                                           s["context"], key)
  grid = schedule.inference_schedule(settings.num_steps, settings.shift, grid=settings.grid)
  used = ["high" if t >= BACKBONE.boundary else "low" for t in grid.timesteps]
  assert "high" in used and "low" in used  # the switch falls inside the schedule
  # The rollout encodes the first frame and its pristine latent itself (the motion is the fixture's: the same
  # first latent and tracks).
  s = {**s, "pristine": codec_lib.pristine(CODEC, s["frames"], K)}
  x = jax.random.normal(key, (B, K, 4, 4, C), jnp.float32)
  for i, name in enumerate(used):
    t = np.full((B,), grid.timesteps[i], np.float32)
    x = x + (grid.sigmas[i + 1] - grid.sigmas[i]) * _by_hand(s, name, x, t)
  want = jnp.clip(CODEC.decode(x), -1.0, 1.0)
  np.testing.assert_allclose(np.asarray(video), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_the_causal_rollout_refuses_two_experts(setup):
  s = setup
  settings = rollout_lib.SampleSettings(num_steps=2, sampler="euler", chunk_frames=1, max_frames=None)
  with pytest.raises(ValueError, match="TI2V-5B family"):
    rollout_lib.sample_latents(MODEL, settings, s["params"], s["first"], s["cond"], s["context"], jax.random.key(0),
                               num_frames=K)


def test_the_trainer_tunes_one_expert_on_its_timesteps():
  c = config_lib.base_config()
  c.model.backbone, c.model.condition, c.model.codec = "wan2.2-i2v-a14b", "i2v", "wan2.1-vae"
  with pytest.raises(ValueError, match=r"model.expert: expected one of \('high', 'low'\)"):
    config_lib.make_world_model(c)
  for expert, t_range in (("high", (900.0, 1000.0)), ("low", (0.0, 900.0))):
    c.model.expert = expert
    model = config_lib.make_world_model(c)
    assert model.expert == expert and not model.two_expert and model.dit_config.experts == ()
    assert model.expert_t_range == t_range == config_lib.make_objective(c).t_range
    assert model.uses_motion == (expert == "high") and model.restores_pristine == (expert == "low")
  c.objective.t_min, c.objective.t_max = 800.0, 1000.0
  with pytest.raises(ValueError, match=r"inside model.expert 'low'"):
    config_lib.make_objective(c)
  c.model.backbone = "custom"
  with pytest.raises(ValueError, match="model.expert: expected '' .a single-expert backbone."):
    config_lib.make_world_model(c)
  with pytest.raises(ValueError, match="WorldModel.expert: expected None or one of"):
    world.WorldModel(MODEL.single_backbone, condition="i2v", latent_channels=C, lora_spec=None, expert="high")
