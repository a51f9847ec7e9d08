"""ActionFlow pytree: validation messages, normalisation against the architecture.md §3 formulas, padding, jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.flow import tracks as tr


def _random_flow(rng, t=5, n=7, width=64, height=48):
  uv = rng.uniform(0, [width, height], size=(t, n, 2)).astype(np.float32)
  vis = rng.random((t, n)) > 0.3
  cat = rng.integers(-1, 3, size=n).astype(np.int8)
  return uv, vis, cat


def test_create_forces_padding_invisible_and_keeps_values():
  rng = np.random.default_rng(0)
  uv, vis, cat = _random_flow(rng)
  flow = tr.ActionFlow.create(uv, vis, cat, width=64, height=48)
  np.testing.assert_array_equal(np.asarray(flow.tracks), uv)
  np.testing.assert_array_equal(np.asarray(flow.visible), vis & (cat >= 0)[None])
  assert flow.num_frames == 5 and flow.num_points == 7
  assert flow.width == 64 and flow.height == 48


@pytest.mark.parametrize("width,height", [(832, 480), (480, 832), (64, 64)])
def test_normalized_matches_design_formula(width, height):
  rng = np.random.default_rng(1)
  uv = rng.uniform(-10, 900, size=(11, 2))
  short = min(width, height)
  expected = np.stack([(2 * uv[:, 0] - width) / short, (2 * uv[:, 1] - height) / short], -1)
  got = np.asarray(tr.to_normalized(jnp.asarray(uv, jnp.float32), width, height))
  np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-5)
  back = np.asarray(tr.from_normalized(jnp.asarray(got), width, height))
  np.testing.assert_allclose(back, uv, rtol=1e-5, atol=1e-3)
  # The short side spans [-1, 1]: its two edges map to -1 and +1.
  edges = np.asarray(tr.to_normalized(jnp.asarray([[0.0, 0.0], [width, height]]), width, height))
  assert np.isclose(edges[:, int(np.argmin([width, height]))], [-1, 1]).all()


def test_inside_image_half_open():
  uv = jnp.asarray([[0.0, 0.0], [63.999, 47.999], [64.0, 10.0], [10.0, 48.0], [-0.001, 3.0]])
  np.testing.assert_array_equal(np.asarray(tr.inside_image(uv, 64, 48)), [True, True, False, False, False])


def test_pad_select_concat_and_jit():
  rng = np.random.default_rng(2)
  uv, vis, cat = _random_flow(rng, n=4)
  cat[:] = [1, 2, 0, 1]
  flow = tr.ActionFlow.create(uv, vis, cat, width=64, height=48)
  padded = tr.pad_flow(flow, 6)
  assert padded.num_points == 6
  np.testing.assert_array_equal(np.asarray(padded.category[4:]), [-1, -1])
  assert not np.asarray(padded.visible[:, 4:]).any()
  with pytest.raises(ValueError, match="num_points"):
    tr.pad_flow(flow, 3)

  keep = jnp.asarray([True, False, True, True, True, False])
  sel = jax.jit(lambda f: f.select(keep))(padded)  # static width/height survive jit
  assert sel.width == 64
  np.testing.assert_array_equal(np.asarray(sel.category), [1, -1, 0, 1, -1, -1])
  assert not np.asarray(sel.visible[:, 1]).any()

  both = tr.concat_flows(flow, padded)
  assert both.num_points == 10
  with pytest.raises(ValueError, match="image size"):
    tr.concat_flows(flow, flow.replace(width=32))


@pytest.mark.parametrize(
    "field,mutate,match",
    [
        ("tracks", lambda uv, vis, cat: (uv[..., :1], vis, cat), r"tracks: expected shape \[T, N, 2\]"),
        ("tracks", lambda uv, vis, cat: (uv.astype(np.int32), vis, cat), "tracks: expected a floating"),
        ("visible", lambda uv, vis, cat: (uv, vis[:-1], cat), r"visible: expected shape \[T, N\]"),
        ("visible", lambda uv, vis, cat: (uv, vis.astype(np.float32), cat), "visible: expected dtype bool"),
        ("category", lambda uv, vis, cat: (uv, vis, cat[:-1]), r"category: expected shape \[N\]"),
        ("category", lambda uv, vis, cat: (uv, vis, np.full_like(cat, 3)), "got 3 at point 0"),
        ("category", lambda uv, vis, cat: (uv, vis, cat.astype(np.float32)), "integer dtype"),
    ],
)
def test_validation_names_field_expected_actual(field, mutate, match):
  rng = np.random.default_rng(3)
  args = mutate(*_random_flow(rng))
  with pytest.raises(ValueError, match=match) as err:
    tr.ActionFlow.create(*args, width=64, height=48, name="demo")
  assert f"demo.{field}" in str(err.value)


def test_nan_and_inf_are_located():
  rng = np.random.default_rng(4)
  uv, vis, cat = _random_flow(rng)
  uv[2, 5, 1] = np.nan
  with pytest.raises(ValueError, match="frame 2, point 5"):
    tr.ActionFlow.create(uv, vis, cat, width=64, height=48)
  uv[2, 5, 1] = np.inf
  with pytest.raises(ValueError, match="finite"):
    tr.validate_flow(uv, vis, cat)
  with pytest.raises(ValueError, match="width"):
    tr.validate_flow(*_random_flow(rng), width=0, height=48)
