"""Open-loop policy evaluation (eval/policies.py, judge.py, policy_stats.py, policy.py): statistics against
scipy and float64 numerics, the policies' executed plans, the judge's geometry against known 3-D paths, its
tracker on a synthetic video, and a rendered rollout judged from its own video."""

import dataclasses

import numpy as np
import pytest
import scipy.stats

from hydra0_jax.data.synth import deformables
from hydra0_jax.data.synth import generate
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.eval import judge as judge_lib
from hydra0_jax.eval import policies as policy_lib
from hydra0_jax.eval import policy as policy_eval
from hydra0_jax.eval import policy_stats as stats
from hydra0_jax.flow import camera as camera_lib

# ------------------------------------------------------------------------------------------- statistics


def test_correlations_match_scipy():
  rng = np.random.default_rng(0)
  x = rng.integers(0, 11, 18) / 10.0  # success rates of 10 rollouts: many ties
  y = np.clip(x + rng.normal(0, 0.15, 18), 0, 1).round(1)
  assert stats.pearson(x, y) == pytest.approx(scipy.stats.pearsonr(x, y)[0], abs=1e-12)
  assert stats.spearman(x, y) == pytest.approx(scipy.stats.spearmanr(x, y)[0], abs=1e-12)
  assert stats.kendall_tau_b(x, y) == pytest.approx(scipy.stats.kendalltau(x, y)[0], abs=1e-12)
  assert stats.pearson(x, np.full(18, 0.3)) is None  # constant: undefined, not NaN
  agree = stats.agreement(x, y)
  assert agree["mae_pp"] == pytest.approx(100 * np.abs(x - y).mean()) and agree["pairs"] == 18


@pytest.mark.parametrize("successes,trials", [(0, 10), (3, 10), (10, 10), (17, 40)])
def test_intervals_match_their_definitions(successes, trials):
  p = np.linspace(0, 1, 200_001)
  phat, z = successes / trials, 1.959963984540054
  # Wilson: the proportions whose score statistic is within z of the estimate.
  inside = p[np.abs(phat - p) <= z * np.sqrt(p * (1 - p) / trials)]
  low, high = stats.wilson_interval(successes, trials)
  assert low == pytest.approx(inside.min(), abs=2e-5) and high == pytest.approx(inside.max(), abs=2e-5)
  # Jeffreys: the 2.5% / 97.5% quantiles of Beta(s + 1/2, n - s + 1/2), by numerical integration.
  a, b = successes + 0.5, trials - successes + 0.5
  mid = 0.5 * (p[1:] + p[:-1])
  cdf = np.concatenate([[0.0], np.cumsum(mid ** (a - 1) * (1 - mid) ** (b - 1))])
  cdf /= cdf[-1]
  low, high = stats.beta_interval(successes, trials)
  assert low == (0.0 if successes == 0 else pytest.approx(np.interp(0.025, cdf, p), abs=2e-4))
  assert high == (1.0 if successes == trials else pytest.approx(np.interp(0.975, cdf, p), abs=2e-4))


def test_ranking_agreement():
  ref = {"a": 0.9, "b": 0.5, "c": 0.1}
  assert stats.ranking(ref, {"a": 0.8, "b": 0.6, "c": 0.0})["same_order"]
  swapped = stats.ranking(ref, {"a": 0.4, "b": 0.6, "c": 0.0})
  assert not swapped["same_order"] and swapped["generated_order"] == ["b", "a", "c"]
  assert swapped["kendall_tau_b"] == pytest.approx(1 / 3)
  assert not stats.ranking(ref, {"a": 0.5, "b": 0.5, "c": 0.0})["same_order"]  # a tie the reference breaks


def test_summary_counts_and_undecided():
  rows = [dict(policy="p", task="push", reference=r, judged=j) for r, j in
          [(True, True), (True, None), (False, False), (False, True)]]
  rows += [dict(policy="q", task="push", reference=False, judged=False)]
  summary = stats.summarise(rows, "judged")
  pair = summary["pairs"][0]
  assert (pair["reference_successes"], pair["generated_successes"], pair["undecided"]) == (2, 2, 1)
  assert summary["confusion"] == dict(true_positive=1, true_negative=2, false_positive=1, false_negative=0,
                                      undecided=1)
  assert summary["accuracy"] == pytest.approx(3 / 5)


def test_object_travel_of_paths_and_its_summary():
  rng = np.random.default_rng(3)
  path = np.cumsum(rng.normal(size=(9, 3)), axis=0)
  verdict = judge_lib.Verdict(success=True, path=path, carried=np.zeros(9, bool), tracked=np.ones(9, int))
  assert judge_lib.travel(verdict) == pytest.approx(np.hypot(*(path[-1, :2] - path[0, :2])))
  lost = dataclasses.replace(verdict, path=np.where(np.arange(9)[:, None] == 8, np.nan, path))
  assert judge_lib.travel(lost) is None
  gen, truth = rng.uniform(0, 0.05, 12), rng.uniform(0.02, 0.1, 12)
  rows = [dict(travel_generated=g, travel_truth=t) for g, t in zip(gen, truth)]
  rows += [dict(travel_generated=None, travel_truth=0.3), dict(travel_generated=0.3)]  # unknown: left out
  summary = stats.travel_summary(rows)
  assert summary["rollouts"] == 12
  assert summary["ratio_of_medians"] == pytest.approx(np.median(gen) / np.median(truth))
  assert summary["pearson"] == pytest.approx(scipy.stats.pearsonr(truth, gen)[0])
  assert stats.travel_summary([])["rollouts"] == 0


# ----------------------------------------------------------------------------------------------- policies


def _plan(duration=2.0):
  times = np.array([0.0, 0.2, 0.33, 0.4, 0.66, 0.86, 0.9, 1.0]) * duration
  positions = np.array([[0.4, 0, 0.2], [0.45, 0, 0.1], [0.45, 0, 0.02], [0.45, 0, 0.02], [0.45, 0, 0.12],
                        [0.45, 0.1, 0.03], [0.45, 0.1, 0.03], [0.45, 0.1, 0.1]])
  grips = np.array([1, 1, 1, 0, 0, 0, 1, 1], float)
  return task_lib.Plan(task="pick_place", effector=0, target=0, goal=np.array([0.45, 0.1]), times=times,
                       positions=positions, grips=grips, direction="left", skill=1.0, caption="c")


def _context(seed=0, duration=2.0):
  from hydra0_jax.data.synth import embodiments

  return dict(rng=np.random.default_rng(seed), embodiment=embodiments.get("arm7"), sites=np.array([[0.4, 0, 0.2]]),
              objects=[], duration=duration, fps=16.0, frames=33)


def test_policy_specs_parse_and_errors_name_the_valid_ones():
  assert policy_lib.get("noisy:sigma=0.03").params == {"sigma": 0.03}
  assert policy_lib.get("corpus").skill is None and policy_lib.get("expert").skill == 1.0
  with pytest.raises(ValueError, match="expected one of"):
    policy_lib.get("perfect")
  with pytest.raises(ValueError, match="KEY in \\['delay'\\]"):
    policy_lib.get("laggy:sigma=1")
  with pytest.raises(ValueError, match="expected a number"):
    policy_lib.get("laggy:delay=soon")
  with pytest.raises(ValueError, match="distinct"):
    policy_eval.plan_rollouts(["expert", "expert"], ["push"], 1, ["arm7"])
  with pytest.raises(ValueError, match="cannot run tasks"):
    policy_eval.plan_rollouts(["expert"], ["pick_place"], 1, ["hand"])


def test_executed_plans_keep_the_task_and_change_the_motion():
  plan, times = _plan(), np.linspace(0, 2.0, 33)
  for name in ("expert", "noisy", "laggy", "offset_grasp", "early_release", "random"):
    executed = policy_lib.get(name)(plan, _context())
    assert executed.goal is plan.goal and executed.task == plan.task and executed.effector == plan.effector
    assert policy_lib.plan_of(executed) is plan
  lag = policy_lib.get("laggy:delay=0.25")(plan, _context())
  for t in times:
    np.testing.assert_array_equal(lag.at(t)[0], plan.at(max(t - 0.5, 0.0))[0])
  early = policy_lib.get("early_release:fraction=0.5")(plan, _context())
  stop = plan.times[2] + 0.5 * (plan.times[-2] - plan.times[2])
  after = [early.at(t) for t in times if t > stop]
  assert all(g == 1.0 for _, g in after) and np.ptp([p for p, _ in after], axis=0).max() == 0
  offset = policy_lib.get("offset_grasp:offset=0.03")(plan, _context())
  shifts = np.array([offset.at(t)[0] - plan.at(t)[0] for t in times if t >= plan.times[1]])
  np.testing.assert_allclose(np.linalg.norm(shifts[:, :2], axis=1), 0.03, atol=1e-12)
  assert np.abs(shifts[:, 2]).max() == 0
  walk = policy_lib.get("random")(plan, _context())
  points = np.array([walk.at(t)[0] for t in times])
  assert points[:, 2].min() >= 0.02 - 1e-12 and points[:, 2].max() <= 0.2 + 1e-12


def test_ou_noise_has_the_stated_spread_and_correlation():
  path = policy_lib.ou_path(np.random.default_rng(1), 200_000, 0.05, 0.02, 0.3, dims=1)[:, 0]
  assert path.std() == pytest.approx(0.02, rel=0.03)
  assert np.corrcoef(path[:-6], path[6:])[0, 1] == pytest.approx(np.exp(-0.3 / 0.3), abs=0.02)


# ---------------------------------------------------------------------------------------------- the judge


def _camera(width=160, height=120):
  eye, target = np.array([1.2, -0.3, 0.7]), np.array([0.45, 0.0, 0.02])
  forward = (target - eye) / np.linalg.norm(target - eye)
  right = np.cross(forward, [0, 0, 1.0])
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  R = np.stack([right, down, forward])  # world -> OpenCV camera rows
  T_CW = np.eye(4)
  T_CW[:3, :3], T_CW[:3, 3] = R, -R @ eye
  return camera_lib.intrinsics_from_fovy(50.0, width, height), T_CW


def test_ray_plane_inverts_the_camera_projection():
  K, T_CW = _camera()
  rng = np.random.default_rng(0)
  world = rng.uniform([0.3, -0.2, 0.0], [0.6, 0.2, 0.1], (50, 3))
  uv, _ = camera_lib.project(K, T_CW, world)  # the project's jnp projection, an independent implementation
  np.testing.assert_allclose(judge_lib.project(K, T_CW, world), np.asarray(uv), atol=1e-3)
  np.testing.assert_allclose(judge_lib.ray_plane(K, T_CW, np.asarray(uv, np.float64), world[:, 2]), world, atol=1e-5)


def _scenario(carry: bool, num=49, half=0.02):
  """A block at rest, grasped at frame 14, lifted 9 cm (carry) or slid along the table (not), moved
  10 cm in y, set down at frame 36; the effector's path and the block's exact surface-point tracks."""
  t = np.arange(num)
  centre0 = np.array([0.45, -0.05, half])
  ee = np.zeros((num, 3))
  approach = np.clip(t / 14, 0, 1)[:, None]
  ee[:] = (1 - approach) * np.array([0.42, -0.1, 0.2]) + approach * centre0
  phase = np.clip((t - 14) / 22, 0, 1)
  height = np.where(carry, 0.09 * np.sin(np.pi * phase), 0.0)
  ee[14:, 1] = centre0[1] + 0.1 * phase[14:]
  ee[14:, 2] = centre0[2] + height[14:]
  ee[37:, 2] += np.linspace(0, 0.08, num - 37)  # the retreat upward, the block left on the table
  centre = np.repeat(centre0[None], num, 0)
  centre[14:37] = ee[14:37]
  centre[37:] = centre[36]
  centre[37:, 2] = half
  rng = np.random.default_rng(3)
  offsets = rng.uniform(-half, half, (12, 3))
  offsets[:, 2] = half  # points on the top face
  K, T_CW = _camera()
  points = centre[:, None] + offsets
  tracks = judge_lib.project(K, T_CW, points)
  spec = judge_lib.JudgeSpec(task="pick_place", goal=np.array([0.45, 0.05]), half_height=half, key0=centre0,
                             query_uv=tracks[0], points=points[0], ee=ee, K=K, T_CW=T_CW, size=(160, 120))
  return spec, tracks, centre


@pytest.mark.parametrize("carry", [True, False])
def test_the_judge_recovers_a_known_path_from_exact_tracks(carry):
  spec, tracks, centre = _scenario(carry)
  verdict = judge_lib.judge_tracks(spec, tracks, np.ones(tracks.shape[:2], bool))
  lifted = centre[:, 2] > spec.half_height + 1.2 * task_lib.LIFT_MIN
  np.testing.assert_array_equal(verdict.carried, lifted)
  resting = np.isclose(centre[:, 2], spec.half_height)
  np.testing.assert_allclose(verdict.path[resting], centre[resting], atol=1e-6)  # on the table: exact
  np.testing.assert_allclose(verdict.path[lifted], centre[lifted], atol=1e-6)  # carried: the effector's move
  # Frames lifted below the threshold are read as resting (where the ray meets the table): off by the
  # parallax of the height, never decided carried.
  assert not verdict.carried[~resting & ~lifted].any()
  truth = task_lib.pick_place_success(centre, spec.goal, spec.half_height)
  assert verdict.success == truth == carry  # a slide to the goal is not a pick and place


@pytest.mark.parametrize("release", [None, 20])
def test_the_judge_follows_a_dragged_rope_point_and_stops_where_it_is_let_go(release):
  # drag_rope: the grasped rope point is pulled 10 cm along the table with the effector 1.5 cm up (under the
  # carried test's lift), or let go at frame `release` (30% of the way) while the effector goes on.
  num, radius = 49, 0.01
  t = np.arange(num)
  key0 = np.array([0.45, -0.05, radius])
  ee = np.repeat(key0[None], num, 0)
  phase = np.clip((t - 14) / 22, 0, 1)
  ee[:, 1] += 0.1 * phase
  ee[14:, 2] += 0.015
  moved = key0 + np.stack([0 * phase, 0.1 * phase, 0 * phase], -1)  # the grasped point, dragged
  if release is not None:
    moved[release:] = moved[release]
  rng = np.random.default_rng(5)
  offsets = np.concatenate([rng.uniform(-0.015, 0.015, (6, 2)), np.zeros((6, 1))], -1)  # rope pixels near it
  K, T_CW = _camera()
  tracks = judge_lib.project(K, T_CW, moved[:, None] + offsets)
  spec = judge_lib.JudgeSpec(task="drag_rope", goal=np.array([0.45, 0.05]), half_height=radius, key0=key0,
                             query_uv=tracks[0], points=key0 + offsets, ee=ee, K=K, T_CW=T_CW, size=(160, 120))
  verdict = judge_lib.judge_tracks(spec, tracks, np.ones(tracks.shape[:2], bool))
  np.testing.assert_allclose(verdict.path[-1], moved[-1], atol=1e-6)
  assert verdict.success == deformables.drag_rope_success(moved[:, None], 0, spec.goal) == (release is None)
  if release is None:
    assert verdict.carried[15:].all() and not verdict.carried[:15].any()
    np.testing.assert_allclose(verdict.path, moved, atol=1e-6)


def test_spec_json_round_trip_fit_and_errors():
  spec, _, _ = _scenario(True)
  again = judge_lib.JudgeSpec.from_json(spec.to_json())
  np.testing.assert_array_equal(again.points, spec.points)
  half = again.fit((80, 60))  # a plain half-size resize
  np.testing.assert_allclose(judge_lib.project(half.K, half.T_CW, spec.points), half.query_uv, atol=1e-9)
  with pytest.raises(ValueError, match="missing \\['ee'\\]"):
    judge_lib.JudgeSpec.from_json({k: v for k, v in spec.to_json().items() if k != "ee"}, where="x")
  with pytest.raises(ValueError, match="task: expected one of"):
    judge_lib.JudgeSpec.from_json({**spec.to_json(), "task": "fold_cloth"})


def test_blob_tracker_follows_a_shaded_disc_over_a_checker():
  h, w, num = 96, 128, 20
  rows, cols = np.mgrid[0:h, 0:w]
  background = np.where(((rows // 12) + (cols // 12)) % 2 == 0, 0, 1)
  palette = np.array([[200, 190, 60], [70, 160, 80]], np.uint8)  # yellow and green tiles
  truth = np.stack([40 + 2.0 * np.arange(num), 50 + 0.7 * np.arange(num)], -1)
  video = np.empty((num, h, w, 3), np.uint8)
  for t in range(num):
    frame = palette[background].astype(np.float64)
    disc = np.hypot(cols + 0.5 - truth[t, 0], rows + 0.5 - truth[t, 1]) < 3.5
    frame[disc] = np.array([40, 60, 210]) * (1.0 - 0.3 * t / num)  # a blue disc, darkening (shadow)
    video[t] = frame.round().astype(np.uint8)
  queries = np.stack([cols[np.hypot(cols + 0.5 - truth[0, 0], rows + 0.5 - truth[0, 1]) < 3.5] + 0.5,
                      rows[np.hypot(cols + 0.5 - truth[0, 0], rows + 0.5 - truth[0, 1]) < 3.5] + 0.5], -1)
  centre, held = judge_lib.track_blob(video, queries)
  assert held.all()
  np.testing.assert_allclose(centre, truth, atol=0.5)
  video[12:, ...] = palette[background]  # the disc disappears: no longer held, the centre stays
  centre, held = judge_lib.track_blob(video, queries)
  assert held[:12].all() and not held[12:].any() and np.ptp(centre[12:], axis=0).max() == 0


def test_blob_tracker_on_a_still_rope_stays_put_and_finds_a_lost_disc_where_it_is_told_to_look():
  h, w, num = 64, 96, 12
  rows, cols = np.mgrid[0:h, 0:w]
  frame = np.full((h, w, 3), (150, 140, 120), np.uint8)
  rope = (np.abs(rows + 0.5 - 30.0) < 1.2) & (cols >= 20) & (cols < 70)  # a thin bar, 2 px x 50 px
  frame[rope] = (30, 60, 200)
  still = np.repeat(frame[None], num, 0)
  end = np.stack([cols[rope & (cols < 25)] + 0.5, rows[rope & (cols < 25)] + 0.5], -1)  # its left end
  # The rest of the rope is in the background ring: it hides the end's colour unless excluded.
  assert not judge_lib.track_blob(still, end)[1][1:].any()
  centre, held = judge_lib.track_blob(still, end, own_colour=judge_lib.ROPE_OWN_COLOUR)
  assert held.all() and np.ptp(centre, axis=0).max() == 0  # mean shift run to its fixed point: no drift

  truth = np.stack([20 + 1.0 * np.arange(num), np.full(num, 30.0)], -1)
  truth[6:] += np.array([30.0, 15.0])  # hidden at frames 4-5, then far beyond the window's reach
  video = np.repeat(np.full((h, w, 3), (150, 140, 120), np.uint8)[None], num, 0)
  for t in set(range(num)) - {4, 5}:
    video[t][np.hypot(cols + 0.5 - truth[t, 0], rows + 0.5 - truth[t, 1]) < 3.0] = (30, 60, 200)
  disc = np.hypot(cols + 0.5 - truth[0, 0], rows + 0.5 - truth[0, 1]) < 3.0
  queries = np.stack([cols[disc] + 0.5, rows[disc] + 0.5], -1)
  centre, held = judge_lib.track_blob(video, queries)
  assert held[:4].all() and not held[4:].any()  # lost for good without a hint
  look = lambda t: [truth[t] + np.array([1.5, -1.0])]  # noqa: E731 - near where it is
  centre, held = judge_lib.track_blob(video, queries, reacquire=look)
  assert held[:4].all() and not held[4:6].any() and held[6:].all()
  np.testing.assert_allclose(centre[6:], truth[6:], atol=0.5)
  elsewhere = lambda t: [truth[t] + np.array([0.0, -12.0])]  # noqa: E731 - nothing of its colour there
  assert not judge_lib.track_blob(video, queries, reacquire=elsewhere)[1][4:].any()
  refused = judge_lib.track_blob(video, queries, reacquire=look, gate=lambda t, old, new: False)[1]
  assert not refused[4:].any()  # a found object still has to pass the gate


def test_a_rendered_rollout_is_judged_from_its_own_video():
  preset = generate.Preset("judge_test", 160, 120, 33, 16, 1, shadows=False, wrist=False, lossless=True)
  rollouts = policy_eval.plan_rollouts(["expert", "early_release"], ["pick_place"], 1, ["arm7"])
  for rollout in rollouts:
    episode = policy_eval.record_rollout(rollout, preset=preset, seed=policy_eval.DEFAULT_SEED)
    record = episode.extra[policy_eval.SPEC_KEY]
    spec = judge_lib.JudgeSpec.from_json(record["judge"]["ext0"])
    assert len(spec.query_uv) >= judge_lib.MIN_POINTS
    # The spec's frame-0 points are where the camera sees them.
    np.testing.assert_allclose(judge_lib.project(spec.K, spec.T_CW, spec.points), spec.query_uv, atol=1e-3)
    verdict = judge_lib.judge_video(spec, episode.cameras["ext0"].video)
    assert verdict.success == record["reference_success"], rollout.policy


def test_simulated_policies_spread_success_on_paired_scenes():
  preset = dataclasses.replace(generate.get_preset("tiny"), num_frames=49)
  outcome = {name: [policy_lib.rollout(policy_lib.get(name), "push", preset=preset, seed=5, index=k,
                                       embodiment="arm7").success for k in range(4)]
             for name in ("expert", "random")}
  assert sum(outcome["expert"]) >= 3 and sum(outcome["random"]) == 0
  a = policy_lib.rollout(policy_lib.get("expert"), "push", preset=preset, seed=5, index=0, embodiment="arm7")
  b = policy_lib.rollout(policy_lib.get("random"), "push", preset=preset, seed=5, index=0, embodiment="arm7")
  np.testing.assert_array_equal(a.result["qpos"][0], b.result["qpos"][0])  # the same scene and start
