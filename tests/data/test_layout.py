"""Dataset layout: bit-exact round trip, atomic writes, validation errors naming file and field, and the
relative 6D end-effector action against an independent scipy computation."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hydra0_jax.data import actions, layout, video_io
from hydra0_jax.flow.egomotion import query_grid
from hydra0_jax.flow.tracks import ActionFlow


def random_quaternions(rng, shape) -> np.ndarray:
  q = rng.normal(size=shape + (4,))
  return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_camera(rng, t, width, height, *, rows=3, cols=4, extras=True, moving=True,
                  depth_encoding="uint16_mm") -> layout.CameraData:
  query = query_grid(height, width, rows, cols)
  n = len(query) + 2  # two padding slots beyond the grid
  tracks = np.concatenate([query, np.zeros((2, 2), np.float32)])[None] + rng.normal(0, 2, (t, n, 2))
  category = np.concatenate([rng.integers(0, 3, len(query)), [-1, -1]]).astype(np.int8)
  flow = ActionFlow.create(tracks.astype(np.float32), rng.random((t, n)) > 0.2, category, width=width,
                           height=height)
  f = 0.8 * height
  K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
  poses = np.tile(np.eye(4), (t, 1, 1))
  poses[:, :3, :3] = Rotation.from_quat(random_quaternions(rng, (t,))).as_matrix()
  poses[:, :3, 3] = rng.normal(size=(t, 3))
  data = layout.CameraData(K=K, T_CW=poses if moving else poses[0], flow=flow,
                           query_points=np.concatenate([query, np.zeros((2, 2), np.float32)]),
                           video=rng.integers(0, 256, (t, height, width, 3), dtype=np.uint8),
                           query_grid=(rows, cols))
  if extras:
    mm = rng.integers(0, 6000, (t, height, width)).astype(np.float32)
    data.depth = (mm / np.float32(1000.0) if depth_encoding == "uint16_mm"
                  else mm.astype(np.float16).astype(np.float32) / 1024)  # float16-exact metres
    data.depth_encoding = depth_encoding
    data.segmentation = rng.integers(-1, 9, (t, height, width)).astype(np.int32)
    data.latents = {"wan2.1_vae": rng.normal(size=(1 + (t - 1) // 4, 2, 3, 16)).astype(np.float32)}
    data.end_effector = (category == 1) & (np.arange(n) % 2 == 0)  # every other robot track (no rng draw)
  return data


def random_states(rng, t, ends=2) -> layout.States:
  pose = np.concatenate([rng.normal(size=(t, ends, 3)), random_quaternions(rng, (t, ends))], -1)
  return layout.States(qpos=rng.normal(size=(t, 9)), joint_targets=rng.normal(size=(t, 8)), ee_pose=pose,
                       gripper=rng.uniform(0, 0.04, (t, ends)), ee_names=tuple(f"ee{i}" for i in range(ends)))


def random_episode(rng, episode_id="ep0", t=9, width=32, height=24, *, cameras=("front", "wrist"), **kwargs):
  streams = {name: random_camera(rng, t, width, height, **kwargs) for name in cameras}
  return layout.Episode(episode_id=episode_id, embodiment_id="arm7", task_id="reach", caption="reach the cube",
                        fps=16.0, states=random_states(rng, t), cameras=streams, success=True, seed=1234,
                        extra={"preset": "tiny"})


def manifest(**overrides) -> layout.Manifest:
  fields = dict(name="toy", fps=16.0, resolution=(32, 24), embodiments={"arm7": "single arm"},
                cameras=("front", "wrist"), splits={"train": ["ep0"], "val": [], "test": []}, license="MIT")
  fields.update(overrides)
  return layout.Manifest(**fields)


# --------------------------------------------------------------------------------------- round trip


def test_round_trip_is_bit_exact(tmp_path):
  rng = np.random.default_rng(0)
  episode = random_episode(rng)
  episode.cameras["wrist"] = random_camera(rng, 9, 32, 24, depth_encoding="float16", moving=False)
  layout.write_manifest(tmp_path, manifest())
  layout.write_episode(tmp_path, episode, lossless=True)
  assert layout.list_episodes(tmp_path) == ["ep0"]
  assert layout.read_manifest(tmp_path) == manifest()
  back = layout.read_episode(tmp_path, "ep0")
  for field in ("episode_id", "embodiment_id", "task_id", "caption", "fps", "success", "seed", "extra"):
    assert getattr(back, field) == getattr(episode, field), field
  for field in ("qpos", "joint_targets", "ee_pose", "gripper"):
    np.testing.assert_array_equal(getattr(back.states, field), getattr(episode.states, field))
  assert back.states.ee_names == episode.states.ee_names
  np.testing.assert_array_equal(back.states.ee_action,
                                actions.relative_ee_action(episode.states.ee_pose, episode.states.gripper))
  assert list(back.cameras) == ["front", "wrist"]
  for name, want in episode.cameras.items():
    got = back.cameras[name]
    np.testing.assert_array_equal(got.video, want.video)  # libx264rgb at qp 0
    for field in ("tracks", "visible", "category"):
      np.testing.assert_array_equal(np.asarray(getattr(got.flow, field)), np.asarray(getattr(want.flow, field)))
    assert (got.flow.width, got.flow.height, got.query_grid) == (32, 24, (3, 4))
    for field in ("K", "T_CW", "query_points", "depth", "segmentation", "end_effector"):
      np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
    assert got.end_effector.dtype == np.bool_ and got.end_effector.any()
    np.testing.assert_array_equal(got.query_frames, np.zeros(want.flow.num_points))
    assert got.depth_encoding == want.depth_encoding and got.depth.dtype == np.float32
    assert sorted(got.latents) == ["wan2.1_vae"]
    np.testing.assert_array_equal(got.latents["wan2.1_vae"], want.latents["wan2.1_vae"])
  assert np.ndim(back.cameras["front"].T_CW) == 3 and np.ndim(back.cameras["wrist"].T_CW) == 2
  light = layout.read_episode(tmp_path, "ep0", cameras=["wrist"], load_video=False, load_extras=False)
  assert list(light.cameras) == ["wrist"] and light.cameras["wrist"].video is None
  assert light.cameras["wrist"].depth is None and not light.cameras["wrist"].latents


def test_lossy_video_and_optional_fields_absent(tmp_path):
  rng = np.random.default_rng(1)
  episode = random_episode(rng, cameras=("front",), extras=False, moving=False)
  episode.success, episode.seed = None, None
  layout.write_episode(tmp_path, episode)
  back = layout.read_episode(tmp_path, "ep0")
  camera = back.cameras["front"]
  assert camera.depth is None and camera.segmentation is None and camera.latents == {}
  # No end-effector flags (as in files written before them): not in tracks.npz, read back as None.
  tracks_npz = os.path.join(layout.episode_dir(tmp_path, "ep0"), "front", "tracks.npz")
  assert camera.end_effector is None and "end_effector" not in np.load(tracks_npz).files
  assert back.success is None and back.seed is None and camera.video.shape == (9, 24, 32, 3)
  with pytest.raises(ValueError, match="even width and height"):
    layout.write_episode(tmp_path, random_episode(rng, "odd", width=33, cameras=("front",)))
  assert layout.list_episodes(tmp_path) == ["ep0"]


# --------------------------------------------------------------------------------------- atomicity


def _entries(root):
  return sorted(os.listdir(os.path.join(root, layout.EPISODES)))


def test_crash_mid_write_leaves_nothing_and_keeps_existing(tmp_path, monkeypatch):
  rng = np.random.default_rng(2)
  first = random_episode(rng)
  layout.write_episode(tmp_path, first, lossless=True)
  calls = []

  def crash_on_second_video(path, frames, fps, **kwargs):
    calls.append(path)
    if len(calls) == 2:  # the first camera's files are already on disk by now
      raise KeyboardInterrupt("simulated crash")
    return video_io.write_mp4(path, frames, fps, **kwargs)

  monkeypatch.setattr(layout.video_io, "write_mp4", crash_on_second_video)
  with pytest.raises(KeyboardInterrupt):
    layout.write_episode(tmp_path, random_episode(rng, "ep1"))
  assert _entries(tmp_path) == ["ep0"]  # no ep1 folder, no hidden partial folder
  calls.clear()
  with pytest.raises(KeyboardInterrupt):
    layout.write_episode(tmp_path, random_episode(rng, "ep0"), overwrite=True)
  assert _entries(tmp_path) == ["ep0"]
  np.testing.assert_array_equal(layout.read_episode(tmp_path, "ep0").cameras["wrist"].video,
                                first.cameras["wrist"].video)
  with pytest.raises(FileExistsError, match="ep0"):
    layout.write_episode(tmp_path, random_episode(rng, "ep0"))


def test_killed_writer_leaves_only_a_hidden_temporary(tmp_path):
  script = textwrap.dedent(f"""
    import os, sys, numpy as np
    sys.path.insert(0, {os.path.dirname(__file__)!r})
    from test_layout import random_episode
    from hydra0_jax.data import layout
    def killed(path, frames, fps, **kwargs):
      open(path, "wb").write(b"partial")
      os._exit(3)  # no cleanup runs: like SIGKILL
    layout.video_io.write_mp4 = killed
    layout.write_episode({str(tmp_path)!r}, random_episode(np.random.default_rng(3), "ep7"))
  """)
  result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
  assert result.returncode == 3, result.stderr
  leftovers = _entries(tmp_path)
  assert len(leftovers) == 1 and leftovers[0].startswith(".tmp-ep7-")
  assert layout.list_episodes(tmp_path) == []
  episode = random_episode(np.random.default_rng(3), "ep7")
  layout.write_episode(tmp_path, episode, lossless=True)  # the rewrite also clears the stale temporary
  assert _entries(tmp_path) == ["ep7"]
  np.testing.assert_array_equal(layout.read_episode(tmp_path, "ep7").cameras["front"].video,
                                episode.cameras["front"].video)


# ---------------------------------------------------------------------------------------- validation


@pytest.fixture
def written(tmp_path):
  layout.write_manifest(tmp_path, manifest())
  layout.write_episode(tmp_path, random_episode(np.random.default_rng(4)), lossless=True)
  return tmp_path, os.path.join(tmp_path, layout.EPISODES, "ep0")


def _rewrite_npz(path, **changes):
  with np.load(path) as archive:
    arrays = {key: archive[key] for key in archive.files}
  arrays.update(changes)
  for key in [k for k, v in changes.items() if v is None]:
    del arrays[key]
  np.savez_compressed(path, **arrays)


@pytest.mark.parametrize("load_video", [True, False])
def test_truncated_or_corrupt_mp4_names_the_file(written, load_video):
  root, folder = written
  path = os.path.join(folder, "wrist.mp4")
  data = open(path, "rb").read()
  for keep in (len(data) // 2, len(data) - 10):  # FFmpeg itself decodes the second without complaint
    open(path, "wb").write(data[:keep])
    with pytest.raises(ValueError, match=r"wrist\.mp4: file: expected complete MP4 boxes, got .*truncated"):
      layout.read_episode(root, "ep0", load_video=load_video)
  open(path, "wb").write(b"\x00" * 64 + data[64:])  # a clobbered header: no box structure left
  with pytest.raises(ValueError, match=r"wrist\.mp4: file: expected an MP4 with a 'moov' index box"):
    layout.read_episode(root, "ep0", load_video=load_video)
  index = data.rfind(b"moov") + 4  # boxes intact, index garbage: FFmpeg finds no video stream
  open(path, "wb").write(data[:index] + b"\xff" * (len(data) - index))
  with pytest.raises(ValueError, match=r"wrist\.mp4: video: expected a decodable H.264 MP4"):
    layout.read_episode(root, "ep0", load_video=load_video)
  layout.read_episode(root, "ep0", cameras=["front"], load_video=load_video)  # the other stream is fine


def test_disagreeing_lengths_name_file_and_field(written):
  root, folder = written
  states = os.path.join(folder, "states.npz")
  with np.load(states) as archive:
    qpos = archive["qpos"]
  _rewrite_npz(states, qpos=qpos[:-1])
  with pytest.raises(ValueError, match=r"states\.npz: qpos: expected shape \[T, nq\] = \(9, \*\), got \(8, 9\)"):
    layout.read_episode(root, "ep0")
  _rewrite_npz(states, qpos=qpos)
  tracks = os.path.join(folder, "front", "tracks.npz")
  with np.load(tracks) as archive:
    short = {key: archive[key][:-2] for key in ("tracks", "visible")}
  _rewrite_npz(tracks, **short)
  with pytest.raises(ValueError, match=r"front[/\\]tracks\.npz: tracks: expected 9 frames"):
    layout.read_episode(root, "ep0")
  _rewrite_npz(tracks, **{key: np.concatenate([v, v[:2]]) for key, v in short.items()})
  rng = np.random.default_rng(5)
  video_io.write_mp4(os.path.join(folder, "front.mp4"), rng.integers(0, 256, (7, 24, 32, 3), np.uint8),
                     16, lossless=True)
  with pytest.raises(ValueError, match=r"front\.mp4: frames: expected 9 frames .* got 7"):
    layout.read_episode(root, "ep0")


def test_unknown_camera_nan_and_missing_field(written):
  root, folder = written
  with pytest.raises(ValueError, match=r"episode\.json: cameras: expected names from .*'top'"):
    layout.read_episode(root, "ep0", cameras=["front", "top"])
  with pytest.raises(ValueError, match=r"cameras: expected names from the manifest's cameras"):
    layout.write_episode(root, random_episode(np.random.default_rng(6), "ep1", cameras=("front", "top")))
  layout.write_manifest(root, manifest(cameras=("front",)))  # the manifest no longer lists the wrist camera
  with pytest.raises(ValueError, match=r"episode\.json: cameras: expected names from the manifest's .*'wrist'"):
    layout.read_episode(root, "ep0")
  layout.write_manifest(root, manifest())
  states = os.path.join(folder, "states.npz")
  with np.load(states) as archive:
    qpos, gripper = archive["qpos"].copy(), archive["gripper"]
  qpos[3, 2] = np.nan
  _rewrite_npz(states, qpos=qpos)
  with pytest.raises(ValueError, match=r"states\.npz: qpos: expected finite values, got nan at index \(3, 2\)"):
    layout.read_episode(root, "ep0")
  _rewrite_npz(states, qpos=np.nan_to_num(qpos), gripper=None)
  with pytest.raises(ValueError, match=r"states\.npz: gripper: expected a field of this name"):
    layout.read_episode(root, "ep0")
  _rewrite_npz(states, gripper=gripper)
  os.remove(os.path.join(folder, "front", "depth.npz"))
  with pytest.raises(ValueError, match=r"front[/\\]depth\.npz: file: expected an \.npz file, got no such file"):
    layout.read_episode(root, "ep0")


def test_bad_in_memory_episodes_and_manifests(tmp_path):
  rng = np.random.default_rng(7)
  episode = random_episode(rng)
  episode.states.joint_targets = episode.states.joint_targets[:5]
  with pytest.raises(ValueError, match=r"states: joint_targets: expected shape \[T, nu\]"):
    layout.write_episode(tmp_path, episode)
  episode = random_episode(rng)
  episode.cameras["front"].segmentation = episode.cameras["front"].segmentation.astype(np.int64)
  with pytest.raises(ValueError, match=r"camera 'front': segmentation: expected dtype i32"):
    layout.write_episode(tmp_path, episode)
  episode = random_episode(rng)
  flags = episode.cameras["front"].end_effector
  flags[np.flatnonzero(np.asarray(episode.cameras["front"].flow.category) == 2)[0]] = True
  with pytest.raises(ValueError, match=r"camera 'front': end_effector: expected True only on embodiment tracks "
                     r"\(category 1\), got True on track \d+ of category 2"):
    layout.write_episode(tmp_path, episode)
  episode.cameras["front"].end_effector = flags[:-1]
  with pytest.raises(ValueError, match=r"camera 'front': end_effector: expected bool of shape \[N\] = \(14,\), "
                     r"got bool \(13,\)"):
    layout.write_episode(tmp_path, episode)
  with pytest.raises(ValueError, match=r"episode_id: expected a name"):
    layout.write_episode(tmp_path, random_episode(rng, ".hidden"))
  assert not os.path.exists(os.path.join(tmp_path, layout.EPISODES, "ep0"))
  with pytest.raises(ValueError, match=r"splits.val: expected disjoint splits"):
    layout.write_manifest(tmp_path, manifest(splits={"train": ["a"], "val": ["a"], "test": []}))
  with pytest.raises(ValueError, match=r"resolution: expected \[W, H\]"):
    layout.write_manifest(tmp_path, manifest(resolution=(32, 0)))
  layout.write_manifest(tmp_path, manifest(resolution=(64, 48)))
  with pytest.raises(ValueError, match=r"cameras.front width/height: expected the manifest's resolution \(64, 48\)"):
    layout.write_episode(tmp_path, random_episode(rng))


# ------------------------------------------------------------------------------- relative ee action


def _reference_action(pose, gripper):
  """Cosmos-style relative pose from t to t+1 in the frame at t, via scipy, one pose at a time."""
  out = np.zeros((len(pose) - 1, 10))
  for t in range(len(pose) - 1):
    r0 = Rotation.from_quat(pose[t, [4, 5, 6, 3]]).as_matrix()  # scipy is scalar-last
    r1 = Rotation.from_quat(pose[t + 1, [4, 5, 6, 3]]).as_matrix()
    rel = r0.T @ r1
    out[t] = np.concatenate([r0.T @ (pose[t + 1, :3] - pose[t, :3]), rel[:, 0], rel[:, 1], [gripper[t + 1]]])
  return out


def test_relative_ee_action_matches_scipy_and_inverts():
  rng = np.random.default_rng(8)
  states = random_states(rng, 12, ends=3)
  action = actions.relative_ee_action(states.ee_pose, states.gripper)
  assert action.shape == (11, 3, 10)
  for e in range(3):
    np.testing.assert_allclose(action[:, e], _reference_action(states.ee_pose[:, e], states.gripper[:, e]),
                               atol=1e-12)
  single = actions.relative_ee_action(states.ee_pose[:, 1], states.gripper[:, 1])
  np.testing.assert_allclose(single, action[:, 1], atol=1e-12)
  poses, gripper = actions.integrate_ee_action(states.ee_pose[0], action, states.gripper[0])
  np.testing.assert_allclose(poses[..., :3], states.ee_pose[..., :3], atol=1e-9)
  sign = np.sign(np.sum(poses[..., 3:] * states.ee_pose[..., 3:], -1, keepdims=True))  # q and -q agree
  np.testing.assert_allclose(poses[..., 3:] * sign, states.ee_pose[..., 3:], atol=1e-9)
  assert (poses[..., 3] >= 0).all()
  np.testing.assert_allclose(gripper, states.gripper, atol=0)
  with pytest.raises(ValueError, match="relative_ee_action: expected ee_pose"):
    actions.relative_ee_action(states.ee_pose[:, :, :6], states.gripper)


def test_matrix_to_quaternion_near_every_branch():
  # Rotations by ~pi about each axis exercise Shepperd's x, y and z branches, identity the w branch.
  rng = np.random.default_rng(9)
  vectors = np.concatenate([np.eye(3) * (np.pi - 1e-7), rng.normal(size=(20, 3)), np.zeros((1, 3))])
  want = Rotation.from_rotvec(vectors)
  got = actions.matrix_to_quat(want.as_matrix())
  np.testing.assert_allclose(np.abs(np.sum(got[:, [1, 2, 3, 0]] * want.as_quat(), -1)), 1, atol=1e-12)
