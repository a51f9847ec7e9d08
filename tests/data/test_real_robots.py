"""Real-robot and user-MJCF embodiments of the corpus generator (data/synth/real_robots.py,
mjcf_embodiment.py, robot_assets.py): the MJCF adaptation on a small robot file written here (always
run), asset lookup from wheels and folders, the missing-package error, the robot-subset extractor, and each
shipped robot when its package is available. `make test` provides gym-aloha's wheel (0.4 MB) and the Panda /
UR5e subset of robosuite's (data/synth/robot_subset.py); the UMI gripper (robosuite-models, 59 MB, the
`robots` extra) is left out of CI and its two tests skip there."""

from __future__ import annotations

import os
import pathlib
import struct
import zipfile

import mujoco
import numpy as np
import pytest

from hydra0_jax.data import layout
from hydra0_jax.data.synth import __main__ as synth_cli
from hydra0_jax.data.synth import embodiments as emb_lib
from hydra0_jax.data.synth import generate as gen
from hydra0_jax.data.synth import mjcf_embodiment, real_robots, robot_assets, robot_subset
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.flow import surface


def _wedge_stl() -> bytes:
  """A binary STL wedge (6 vertices, 8 faces) 5 x 4 x 3 cm: the palm, so a mesh geom is in the robot."""
  v = [(-0.025, -0.02, 0.0), (0.025, -0.02, 0.0), (0.025, 0.02, 0.0), (-0.025, 0.02, 0.0), (-0.025, -0.02, 0.03),
       (0.025, -0.02, 0.03)]
  faces = [(0, 2, 1), (0, 3, 2), (0, 1, 5), (0, 5, 4), (3, 4, 5), (3, 5, 2), (0, 4, 3), (1, 2, 5)]
  out = b"hydra0 test wedge".ljust(80, b" ") + struct.pack("<I", len(faces))
  for f in faces:
    out += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v[i]) for i in f) + b"\0\0"
  return out


# A 5-DoF arm written the way robot MJCFs come: degrees, a meshdir, torque motors, a visual twin on the
# base, a floor and a light in the worldbody, a keyframe and a sensor. The hand's z axis points along the
# fingers (euler 90 degrees about y), the site `tool` sits between the fingertips.
TESTBOT = """<mujoco model="testbot">
  <compiler angle="degree" meshdir="meshes"/>
  <asset><mesh name="wedge" file="wedge.stl"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <light name="lamp" pos="0 0 2"/>
    <body name="base">
      <geom name="base_vis" type="cylinder" size="0.05 0.03" pos="0 0 0.03" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.25 1"/>
      <geom name="base_col" type="cylinder" size="0.05 0.03" pos="0 0 0.03" group="0"/>
      <body name="l1" pos="0 0 0.06">
        <joint name="yaw" axis="0 0 1" range="-150 150" damping="1"/>
        <geom name="l1_geom" type="capsule" size="0.03" fromto="0 0 0 0 0 0.14"/>
        <body name="l2" pos="0 0 0.16">
          <joint name="shoulder" axis="0 1 0" range="-100 100" damping="1"/>
          <geom name="l2_geom" type="capsule" size="0.025" fromto="0 0 0 0.25 0 0"/>
          <body name="l3" pos="0.25 0 0">
            <joint name="elbow" axis="0 1 0" range="-150 150" damping="1"/>
            <geom name="l3_geom" type="capsule" size="0.02" fromto="0 0 0 0.22 0 0"/>
            <body name="hand" pos="0.25 0 0" euler="0 90 0">
              <joint name="wrist" axis="0 1 0" range="-150 150" damping="1"/>
              <joint name="roll" axis="0 0 1" range="-170 170" damping="1"/>
              <geom name="palm" type="mesh" mesh="wedge" pos="0 0 -0.01" rgba="0.8 0.8 0.85 1"/>
              <site name="tool" pos="0 0 0.1"/>
              <body name="f1" pos="0 0 0.03">
                <joint name="f1" type="slide" axis="0 1 0" range="0 0.04" damping="5"/>
                <geom name="f1_geom" type="box" size="0.009 0.007 0.04" pos="0 0.007 0.04" friction="1.5 0.01 0.001"/>
              </body>
              <body name="f2" pos="0 0 0.03">
                <joint name="f2" type="slide" axis="0 -1 0" range="0 0.04" damping="5"/>
                <geom name="f2_geom" type="box" size="0.009 0.007 0.04" pos="0 -0.007 0.04" friction="1.5 0.01 0.001"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality><joint joint1="f2" joint2="f1"/></equality>
  <actuator>
    <motor name="m_yaw" joint="yaw" ctrlrange="-40 40"/>
    <motor name="m_shoulder" joint="shoulder" ctrlrange="-40 40"/>
    <motor name="m_elbow" joint="elbow" ctrlrange="-30 30"/>
    <motor name="m_wrist" joint="wrist" ctrlrange="-10 10"/>
    <position name="grip" joint="f1" kp="200" kv="20" ctrlrange="0 0.04"/>
  </actuator>
  <sensor><jointpos name="yaw_pos" joint="yaw"/></sensor>
  <keyframe><key name="home" qpos="0 0 0 0 0 0 0"/></keyframe>
</mujoco>
"""
# Hand pointing down in front of the base (the three pitches sum to 90 degrees).
TESTBOT_HOME = {"shoulder": -0.35, "elbow": 1.1, "wrist": 0.8222}

GRIPPER = """<mujoco model="testgrip">
  <worldbody>
    <body name="palm">
      <geom name="palm_geom" type="box" size="0.02 0.05 0.02"/>
      <site name="tip" pos="0 0 0.09"/>
      <body name="left" pos="0 0 0.02"><joint name="left" type="slide" axis="0 1 0" range="0 0.04" damping="5"/>
        <geom type="box" size="0.008 0.006 0.035" pos="0 0.006 0.035"/></body>
      <body name="right" pos="0 0 0.02"><joint name="right" type="slide" axis="0 -1 0" range="0 0.04" damping="5"/>
        <geom type="box" size="0.008 0.006 0.035" pos="0 -0.006 0.035"/></body>
    </body>
  </worldbody>
  <equality><joint joint1="right" joint2="left"/></equality>
  <actuator><position name="squeeze" joint="left" kp="200" kv="20" ctrlrange="0 0.04"/></actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def testbot(tmp_path_factory):
  folder = tmp_path_factory.mktemp("testbot")
  (folder / "meshes").mkdir()
  (folder / "meshes" / "wedge.stl").write_bytes(_wedge_stl())
  (folder / "testbot.xml").write_text(TESTBOT)
  (folder / "testgrip.xml").write_text(GRIPPER)
  emb = real_robots.register(str(folder / "testbot.xml"), "tool", ["grip"], name="testbot", home=TESTBOT_HOME,
                             wrist_camera=mjcf_embodiment.WristCamera("hand", (0.06, 0.0, 0.0), (-0.287, 0.0, 0.958),
                                                                      (1.0, 0.0, 0.0)))
  grip = real_robots.register(str(folder / "testgrip.xml"), "tip", [("squeeze", 0.04, 0.0)], name="testgrip",
                              floating=True, base_pos=(0.45, 0.0, 0.25), base_quat=(0.0, 1.0, 0.0, 0.0))
  return folder, emb, grip


def _run(name: str, task: str, seed: int = 3, frames: int = 17, index: int = 0):
  rng, _, _, emb, specs, model, data = gen.episode_scene("tiny", seed, index, embodiment=name, task=task)
  controller = task_lib.Controller(model, emb)
  sites = gen.place_effectors(rng, controller, data)
  plan = task_lib.make_plan(task, rng, emb, sites, specs, (frames - 1) / gen.FPS)
  result = task_lib.simulate(model, data, controller, plan, sites, frames, gen.FPS)
  return emb, model, controller, plan, result, specs


def _check_stable(model, result):
  """Finite states, bounded speeds, no deep interpenetration at any recorded frame."""
  assert all(np.isfinite(v).all() for v in result.values())
  data = mujoco.MjData(model)
  worst = 0.0
  for t in range(len(result["qpos"])):
    data.qpos[:] = result["qpos"][t]
    if model.nmocap:
      data.mocap_pos[:], data.mocap_quat[:] = result["mocap_pos"][t], result["mocap_quat"][t]
    mujoco.mj_forward(model, data)
    worst = min([worst] + [c.dist for c in data.contact[:data.ncon]])
  assert worst > -0.01, f"penetration {worst:.4f} m"
  speed = np.abs(np.diff(result["qpos"], axis=0)).max() * gen.FPS
  assert speed < 20.0, speed


def test_user_mjcf_is_adapted_to_the_controller(testbot):
  folder, emb, _ = testbot
  assert emb_lib.get("testbot") is emb and "testbot" in real_robots.registered()
  assert emb.roots == ("testbot_base",) and emb.effectors[0].site == "testbot_tool"
  assert emb.effectors[0].grip == (("testbot_grip", 0.04, 0.0),)  # open / closed from the ctrlrange
  *_, model, data = gen.episode_scene("tiny", 0, 0, embodiment="testbot", task="reach")
  names = lambda obj, n: [mujoco.mj_id2name(model, obj, i) for i in range(n)]  # noqa: E731
  acts = names(mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu)
  # Motors replaced by servos keeping their torque limits; the roll joint (no actuator) gets one too.
  assert not [a for a in acts if a.startswith("testbot_m_")]
  assert emb.effectors[0].arm_actuators == tuple(f"testbot_{j}_servo" for j in ("yaw", "shoulder", "elbow", "wrist", "roll"))
  elbow = acts.index("testbot_elbow_servo")
  np.testing.assert_allclose(model.actuator_forcerange[elbow], [-30, 30])
  assert model.actuator_gainprm[elbow, 0] == 300.0 and model.actuator_biasprm[elbow, 1] == -300.0
  # Degrees stay degrees: the hand is turned 90 degrees about y, not 90 radians.
  hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "testbot_hand")
  np.testing.assert_allclose(model.body_quat[hand], [np.sqrt(0.5), 0, np.sqrt(0.5), 0], atol=1e-6)
  # Only the gripper collides (with table and objects), without contacts inside it; the base's collision
  # twin is hidden from the renderer; floor, light, keyframe and sensor are gone; every geom has a material.
  geoms = names(mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
  for name in ("testbot_palm", "testbot_f1_geom", "testbot_f2_geom"):
    assert (model.geom_contype[geoms.index(name)], model.geom_conaffinity[geoms.index(name)]) == (2, 2)
  for name in ("testbot_l1_geom", "testbot_base_col", "testbot_base_vis"):
    assert model.geom_contype[geoms.index(name)] == model.geom_conaffinity[geoms.index(name)] == 0
  assert model.geom_group[geoms.index("testbot_base_col")] == mjcf_embodiment.HIDDEN_GROUP
  assert model.geom_group[geoms.index("testbot_l1_geom")] == 0  # no visual twin: stays visible
  assert model.nexclude == 3 and model.nkey == 0 and model.nsensor == 0
  assert "testbot_floor" not in geoms and model.nlight == 2  # the scene's key and fill
  robot = surface.body_categories(model, list(emb.roots))[model.geom_bodyid] == 1
  assert (model.geom_matid[robot] >= 0).all()
  assert "wrist" in names(mujoco.mjtObj.mjOBJ_CAMERA, model.ncam)
  # Home: the hand points down, fingers open, servos on their joints.
  site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "testbot_tool")
  assert data.site_xmat[site].reshape(3, 3)[2, 2] < -0.99
  assert data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "testbot_f1")]] == 0.04


@pytest.mark.parametrize("name", ["testbot", "testgrip"])
def test_user_mjcf_reaches_stably(testbot, name):
  emb, model, controller, plan, result, _ = _run(name, "reach")
  _check_stable(model, result)
  assert (emb.effectors[0].mocap_body is not None) == (name == "testgrip")
  final = result["ee_pose"][-1, plan.effector, :3]
  assert np.linalg.norm(final - plan.positions[-1]) < 0.03
  assert np.linalg.norm(final - result["ee_pose"][0, plan.effector, :3]) > 0.01


def test_user_mjcf_episode_on_disk(testbot, tmp_path):
  """The generator's whole path: manifest with the user robot, rendering, exact tracks on its pixels."""
  written = gen.generate(tmp_path, "tiny", 2, seed=1, embodiments=["testbot", "testgrip"], task="pick_place",
                         progress=False)
  assert written == ["ep000000", "ep000001"]
  manifest = layout.read_manifest(tmp_path)
  assert manifest.embodiments["testbot"] == emb_lib.get("testbot").description and "arm7" in manifest.embodiments
  for index, name in enumerate(["testbot", "testgrip"]):
    episode = layout.read_episode(tmp_path, gen.episode_id(index))
    assert episode.embodiment_id == name and set(episode.cameras) == {"ext0"} | ({"wrist"} if name == "testbot" else set())
    *_, emb, _, model, _ = gen.episode_scene("tiny", 1, index, embodiment=name, task="pick_place")
    _assert_robot_tracks(episode, model, emb)


def test_user_mjcf_registration_travels_to_workers(testbot, monkeypatch):
  """Workers are spawned processes: generate.generate hands them register's arguments (picklable), and
  their initializer registers the same embodiment again."""
  import pickle

  args = pickle.loads(pickle.dumps({"testgrip": real_robots.registered()["testgrip"]}))
  monkeypatch.setattr(real_robots, "_USER", {})
  monkeypatch.setattr(real_robots, "_USER_ARGS", {})
  with pytest.raises(ValueError, match="embodiment: expected one of"):
    emb_lib.get("testgrip")
  gen._init_worker(args)
  assert emb_lib.get("testgrip").effectors == testbot[2].effectors and "testbot" not in real_robots.registered()


def _assert_robot_tracks(episode, model, emb, *, min_hits: float = 0.8):
  robot_geom = surface.body_categories(model, list(emb.roots))[model.geom_bodyid] == 1
  for cam, data in episode.cameras.items():
    tracks, visible = np.asarray(data.flow.tracks), np.asarray(data.flow.visible)
    robot = np.asarray(data.flow.category) == 1
    h, w = data.depth.shape[1:]
    hits = total = 0
    for t in range(episode.num_frames):
      sel = visible[t] & robot
      labels = data.segmentation[t, np.clip(tracks[t, sel, 1].astype(int), 0, h - 1),
                                 np.clip(tracks[t, sel, 0].astype(int), 0, w - 1)]
      hits += int(((labels >= 0) & robot_geom[np.maximum(labels, 0)]).sum())
      total += int(sel.sum())
    assert total > 0 and hits / total > min_hits, (cam, hits, total)
    seen = np.unique(data.segmentation[data.segmentation >= 0])
    assert not (model.geom_group[seen] == mjcf_embodiment.HIDDEN_GROUP).any()  # collision twins never drawn


def test_user_mjcf_bad_input(testbot, tmp_path):
  folder, *_ = testbot
  path = str(folder / "testbot.xml")
  with pytest.raises(ValueError, match="effector site: expected a site of the MJCF.*'nose'"):
    real_robots.user_embodiment(path, "nose", ["grip"], name="bad1")
  with pytest.raises(ValueError, match="gripper actuator: expected an actuator of the MJCF.*'pinch'"):
    real_robots.user_embodiment(path, "tool", ["pinch"], name="bad2")
  with pytest.raises(ValueError, match="home: expected hinge / slide joints"):
    real_robots.user_embodiment(path, "tool", ["grip"], name="bad3", home={"knee": 0.1})
  with pytest.raises(ValueError, match="path: expected an MJCF file"):
    real_robots.user_embodiment(str(tmp_path / "none.xml"), "tool", ["grip"])
  with pytest.raises(ValueError, match="gripper_actuators: expected one entry per end effector"):
    real_robots.user_embodiment(path, ["tool", "tool"], [["grip"], ["grip"], ["grip"]], name="bad4")
  with pytest.raises(ValueError, match="name: expected a name not taken"):
    real_robots.register(path, "tool", ["grip"], name="arm7")
  with pytest.raises(ValueError, match="embodiment: expected one of .*'aloha'.*got 'octopus'"):
    emb_lib.get("octopus")


@pytest.mark.slow
def test_mjx_route_without_contacts(testbot):
  """MJX 3.17 refuses the box table next to a cylinder object; the contact-free copy serves the MJX track
  route, with the C API's body poses."""
  from mujoco import mjx

  from hydra0_jax.flow import kinematic

  seed = next(s for s in range(20) if any(o.kind == "cylinder" for o in gen.episode_scene(
      "tiny", s, 0, embodiment="testbot", task="reach")[4]))
  *_, model, data = gen.episode_scene("tiny", seed, 0, embodiment="testbot", task="reach")
  with pytest.raises(NotImplementedError, match="collisions not implemented"):
    mjx.put_model(model)
  xpos, _ = kinematic.body_poses_mjx(mjcf_embodiment.mjx_kinematics_model(model), data.qpos[None])
  np.testing.assert_allclose(np.asarray(xpos)[0], kinematic.body_poses_cpu(model, data.qpos[None])[0][0], atol=1e-5)
  assert model.geom_contype.any()  # the copy's changes stay in the copy


def test_assets_from_wheels_and_folders(tmp_path):
  """A wheel is a zip: includes inline, meshdir resolves, files get package paths, duplicate assets go."""
  robot = ('<mujoco><compiler meshdir="parts"/><include file="deps.xml"/><worldbody><body name="b">'
           '<joint name="j"/><geom type="mesh" mesh="w"/></body></worldbody></mujoco>')
  deps = '<mujocoinclude><asset><mesh name="w" file="wedge.stl"/><mesh name="w" file="wedge.stl"/></asset></mujocoinclude>'
  files = {"pkg/assets/robot.xml": robot, "pkg/assets/deps.xml": deps, "pkg/assets/parts/wedge.stl": _wedge_stl()}
  wheel = tmp_path / "pkg-1.0-py3-none-any.whl"
  with zipfile.ZipFile(wheel, "w") as z:
    for name, content in files.items():
      z.writestr(name, content)
  for name, content in files.items():
    (tmp_path / "unpacked" / name).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / "unpacked" / name).write_bytes(content if isinstance(content, bytes) else content.encode())
  for source in (robot_assets._from_entry("pkg", str(wheel)), robot_assets._from_entry("pkg", str(tmp_path)),
                 robot_assets._from_entry("pkg", str(tmp_path / "unpacked"))):
    xml, assets = robot_assets.load_mjcf(source, "assets/robot.xml")
    assert list(assets) == ["pkg/assets/parts/wedge.stl"] and xml.count("<mesh") == 1
    model = mujoco.MjSpec.from_string(xml, assets=assets).compile()
    assert model.nmesh == 1 and model.njnt == 1
  assert robot_assets._from_entry("other", str(wheel)) is None
  with pytest.raises(FileNotFoundError, match="robot.xmx: expected a file of package pkg"):
    robot_assets._from_entry("pkg", str(wheel)).read("assets/robot.xmx")


def test_robot_subset_unpacks_what_the_robot_reads(tmp_path, monkeypatch):
  # A fake robosuite wheel: the test arm's MJCF, its mesh and a large file no robot reads. The subset holds the
  # first two only, builds the same model, and a second call with the same robots keeps it.
  wheel = tmp_path / "robosuite-1.5.2-py3-none-any.whl"
  with zipfile.ZipFile(wheel, "w") as archive:
    archive.writestr("robosuite/models/assets/robots/testbot/robot.xml", TESTBOT)
    archive.writestr("robosuite/models/assets/robots/testbot/meshes/wedge.stl", _wedge_stl())
    archive.writestr("robosuite/models/assets/unused/huge.obj", b"v 0 0 0\n" * 10000)
  load = lambda: robot_assets.load_spec(robot_assets.locate("robosuite"),  # noqa: E731
                                        "models/assets/robots/testbot/robot.xml")
  monkeypatch.setitem(real_robots.ROBOTS, "testarm", ("robosuite", None, load))
  monkeypatch.delenv(robot_assets.ENV, raising=False)
  out = tmp_path / "assets"
  target = robot_subset.extract(str(wheel), ["testarm"], str(out))
  files = sorted(str(p.relative_to(target)) for p in pathlib.Path(target).rglob("*") if p.is_file())
  assert files == ["hydra0_subset.json", "models/assets/robots/testbot/meshes/wedge.stl",
                   "models/assets/robots/testbot/robot.xml"]
  assert os.listdir(out) == ["robosuite"]  # no staging folder left
  monkeypatch.setenv(robot_assets.ENV, str(out))
  robot_assets._locate.cache_clear()
  from_subset = load().compile()
  monkeypatch.setenv(robot_assets.ENV, str(wheel))
  robot_assets._locate.cache_clear()
  from_wheel = load().compile()
  assert (from_subset.nbody, from_subset.nmesh, from_subset.nmeshvert) == (from_wheel.nbody, from_wheel.nmesh,
                                                                           from_wheel.nmeshvert)
  robot_assets._locate.cache_clear()
  stamp = os.path.getmtime(os.path.join(target, "hydra0_subset.json"))
  assert robot_subset.extract(str(wheel), ["testarm"], str(out)) == target
  assert os.path.getmtime(os.path.join(target, "hydra0_subset.json")) == stamp
  assert robot_subset.main(["--wheel", str(tmp_path / "nope.whl"), "--robots", "testarm", "--out", str(out)]) == 2
  assert robot_subset.main(["--wheel", str(wheel), "--robots", "octopus", "--out", str(out)]) == 2


def test_missing_package_says_what_to_install(tmp_path, monkeypatch):
  monkeypatch.setenv(robot_assets.ENV, str(tmp_path))
  monkeypatch.setattr(robot_assets.importlib.util, "find_spec", lambda name: None)
  for name, hint in (("panda", "pip install --no-deps robosuite==1.5.2"), ("umi", "pip install 'hydra0_jax[robots]'"),
                     ("aloha", "pip install --no-deps gym-aloha==0.1.5")):
    with pytest.raises(robot_assets.MissingRobotAssets, match="HYDRA0_ROBOT_ASSETS") as err:
      emb_lib.get(name)
    assert hint in str(err.value) and f"embodiment {name!r}" in str(err.value)
    assert not real_robots.available(name)
  with pytest.raises(robot_assets.MissingRobotAssets, match="pip install --no-deps robosuite"):
    gen.generate(tmp_path / "corpus", "tiny", 1, embodiments=["ur5e"], progress=False)
  with pytest.raises(SystemExit):  # the CLI knows the names, and still refuses unknown ones
    synth_cli.main(["--out", str(tmp_path), "--episodes", "1", "--embodiments", "octopus"])


# --------------------------------------------------------------------------------- shipped robots


def _need(name: str):
  if not real_robots.available(name):
    module = real_robots.ROBOTS[name][0]
    pytest.skip(f"{name}: package {robot_assets.PACKAGES[module].dist} not found; {robot_assets.install_hint(module)}")


@pytest.mark.parametrize("name", sorted(real_robots.ROBOTS))
def test_real_robot_reaches_stably(name):
  _need(name)
  results = [_run(name, "reach", seed=3, index=index) for index in (1, 2)]
  for emb, model, controller, plan, result, _ in results:
    _check_stable(model, result)
    site = controller.effectors[plan.effector]["site"]
    assert np.linalg.norm(result["ee_pose"][-1, plan.effector, :3] - plan.positions[-1]) < 0.03, name
    data = mujoco.MjData(model)
    data.qpos[:] = result["qpos"][-1]
    if model.nmocap:
      data.mocap_pos[:], data.mocap_quat[:] = result["mocap_pos"][-1], result["mocap_quat"][-1]
    mujoco.mj_forward(model, data)
    assert data.site_xmat[site].reshape(3, 3)[2, 2] < -0.97  # still pointing down
  assert any(task_lib.reach_success(r[4]["ee_pose"][-1, r[3].effector, :3], r[3].goal) for r in results)


@pytest.mark.parametrize("name", sorted(real_robots.ROBOTS))
def test_real_robot_episode_renders_and_tracks(name, tmp_path):
  _need(name)
  emb = emb_lib.get(name)
  assert (name == "ur5e") == emb.held_out
  gen.generate(tmp_path, "tiny", 1, seed=2, embodiments=[name], task="push", progress=False)
  manifest = layout.read_manifest(tmp_path)
  assert manifest.embodiments[name].startswith("held_out" if emb.held_out else emb.description)
  episode = layout.read_episode(tmp_path, gen.episode_id(0))
  assert set(episode.cameras) == {"ext0", "wrist"} and isinstance(episode.success, bool)
  assert episode.states.ee_names == tuple(e.site for e in emb.effectors)
  *_, model, _ = gen.episode_scene("tiny", 2, 0, embodiment=name, task="push")
  assert (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH).sum() > 5  # the real meshes are in the scene
  _assert_robot_tracks(episode, model, emb)


def test_aloha_parallel_grippers_pick_and_place():
  """Longer episodes: the scripted pick and place succeeds for some seeds (5 s, the small preset's length)."""
  from hydra0_jax.flow import kinematic

  _need("aloha")
  outcomes = []
  for index in (0, 2):
    emb, model, _, plan, result, specs = _run("aloha", "pick_place", seed=3, index=index, frames=81)
    _check_stable(model, result)
    xpos, _ = kinematic.body_poses_cpu(model, result["qpos"])
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in specs]
    outcomes.append(bool(task_lib.evaluate(plan, result, xpos[:, ids], specs)))
  assert any(outcomes), outcomes

