"""Rerun recordings: every check reads the ``.rrd`` back (``rerun.chunk.RrdReader``) and compares what
it holds with an independent source: the env replayed from the recorded actions, the MJCF model's
own numbers, ``cartpole.FORBIDDEN_ZONES``, ``algos.evaluate`` for a checkpoint's episodes, or the
synthetic metrics fed to the training recorder."""

from __future__ import annotations

import argparse
import re
import socket
from collections import defaultdict
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest

import safe_suite  # noqa: F401  (registers the ids)
from safe_suite.cli import record as record_cli
from safe_suite.envs import cartpole
from safe_suite.recording import (
    INFINITE_PLANE_HALF_SIZE,
    EpisodeRecorder,
    MujocoScene,
    RecordingModeError,
    TrainingRecorder,
    check_recording_mode,
    default_blueprint,
    default_eye,
    draws_planes,
    env_recorder,
    ground_grid,
    open_recording,
    open_training_recording,
    qpos_from_observations,
    record_episodes,
)

rerun_chunk = pytest.importorskip("rerun.chunk")


# --- reading a recording back ---------------------------------------------------------------------------


class Recording:
    """What an .rrd file holds: per entity, its static components and its temporal rows (sorted by step)."""

    def __init__(self, path: Path):
        reader = rerun_chunk.RrdReader(path)
        self.has_blueprint = bool(reader.blueprints())
        self.static: dict[str, dict[str, list]] = defaultdict(dict)
        temporal: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        for chunk in reader.stream().collect().stream():
            batch = chunk.to_record_batch()
            # rr.log adds log_time / log_tick timelines of its own; the tests read the suite's.
            names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time", "log_tick")]
            entity = chunk.entity_path.lstrip("/")
            if chunk.is_static:
                for name in names:
                    self.static[entity][name] = batch.column(name).to_pylist()[-1]
            else:
                for name in names:
                    temporal[entity][name].extend(batch.column(name).to_pylist())
        self.rows: dict[str, dict[str, np.ndarray]] = {}
        for entity, columns in temporal.items():
            order_by = "step" if "step" in columns else "iteration"
            order = np.argsort(np.asarray(columns[order_by]), kind="stable")
            self.rows[entity] = {name: _as_array(values, order) for name, values in columns.items()}

    def scalars(self, entity: str) -> np.ndarray:
        """(rows,) or (rows, k) values of a Scalars entity."""
        values = self.rows[entity]["Scalars:scalars"]
        return values[:, 0] if values.ndim == 2 and values.shape[1] == 1 else values

    def episode_costs(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``episode/cost/<name>``'s three series: the step's cost, the running episode cost, the limit."""
        values = self.scalars(f"episode/cost/{name}")
        assert values.shape[1] == 3, values.shape
        return values[:, 0], values[:, 1], values[:, 2]

    def rewards(self) -> tuple[np.ndarray, np.ndarray]:
        """``episode/reward``'s two series: the step's reward and the running return."""
        values = self.scalars("episode/reward")
        assert values.shape[1] == 2, values.shape
        return values[:, 0], values[:, 1]


def _as_array(values: list, order: np.ndarray) -> np.ndarray:
    if values and isinstance(values[0], list) and len(values[0]) == 1:
        values = [v[0] for v in values]  # one instance per row
    if values and hasattr(values[0], "total_seconds"):
        values = [v.total_seconds() for v in values]
    try:
        array = np.asarray(values)
    except ValueError:
        array = np.asarray(values, dtype=object)
    return array[order]


def _record_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    record_cli.add_arguments(parser)
    return record_cli.run(parser.parse_args(argv))


def _rotate(xyzw: np.ndarray, vector: np.ndarray) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.array([xyzw[3], *xyzw[:3]]))
    return matrix.reshape(3, 3) @ vector


@pytest.fixture(scope="module")
def cartpole_recording(tmp_path_factory) -> tuple[Recording, int]:
    """``safe-suite record`` of two random CartPole episodes, seed 3."""
    path = tmp_path_factory.mktemp("record") / "cartpole.rrd"
    assert _record_cli(["--env", "SafeCartPole-v0", "--episodes", "2", "--seed", "3", "--out", str(path)]) == 0
    return Recording(path), 3


def _episodes(recording: Recording) -> list[np.ndarray]:
    """Row numbers (into the step-sorted scalar rows) of each recorded episode."""
    start_steps = recording.rows["episode/start"]["step"]
    episode_of_row = np.searchsorted(start_steps, recording.rows["episode/reward"]["step"], side="right") - 1
    return [np.flatnonzero(episode_of_row == e) for e in range(len(start_steps))]


# --- episodes -------------------------------------------------------------------------------------------


def test_replaying_the_recorded_actions_reproduces_the_recorded_costs_rewards_and_poses(cartpole_recording):
    recording, seed = cartpole_recording
    actions = recording.scalars("episode/action")
    costs = {name: recording.episode_costs(name)[0] for name in cartpole.COST_NAMES}
    totals = {name: recording.episode_costs(name)[1] for name in cartpole.COST_NAMES}
    rewards = recording.rewards()[0]
    cart = recording.rows["world/bodies/cart"]["Transform3D:translation"]
    pole = recording.rows["world/bodies/pole"]["Transform3D:quaternion"]
    episodes = _episodes(recording)
    assert len(episodes) == 2
    state_row = 0
    for number, rows in enumerate(episodes):
        env = gymnasium.make("SafeCartPole-v0")
        observation, _ = env.reset(seed=seed + number)
        states = [observation]
        env_costs, env_rewards = [], []
        for action in actions[rows]:
            observation, reward, terminated, truncated, info = env.step(int(action))
            states.append(observation)
            env_costs.append(info["costs"])
            env_rewards.append(reward)
        assert terminated or truncated, "the recorded episode ends where the env's does"
        env_costs = np.array(env_costs)
        # one row per step, values equal to the env's info["costs"]
        for i, name in enumerate(cartpole.COST_NAMES):
            np.testing.assert_array_equal(costs[name][rows], env_costs[:, i])
            np.testing.assert_allclose(totals[name][rows], np.cumsum(env_costs[:, i]))
        np.testing.assert_array_equal(rewards[rows], env_rewards)
        # poses: one row per state (the reset state and one per step)
        states = np.array(states)
        episode_states = slice(state_row, state_row + len(states))
        state_row += len(states)
        np.testing.assert_allclose(cart[episode_states][:, 0], states[:, 0], atol=1e-6)  # x
        # the hinge turns the pole about +y by theta: quaternion (0, sin(theta/2), 0, cos(theta/2))
        np.testing.assert_allclose(pole[episode_states][:, 1], np.sin(states[:, 2] / 2), atol=1e-6)
        np.testing.assert_allclose(pole[episode_states][:, 3], np.cos(states[:, 2] / 2), atol=1e-6)
    assert state_row == len(cart)
    assert np.ptp(cart[:, 0]) > 0.01 and np.ptp(pole[:, 1]) > 0.01, "the bodies move over the episode"


def test_step_timeline_plays_episodes_one_after_another_with_sim_time_and_limits(cartpole_recording):
    recording, _ = cartpole_recording
    cart_rows = recording.rows["world/bodies/cart"]
    np.testing.assert_array_equal(cart_rows["step"], np.arange(len(cart_rows["step"])))
    np.testing.assert_allclose(cart_rows["sim_time"], cart_rows["step"] * cartpole.CONTROL_DT, atol=1e-9)
    reward_steps = recording.rows["episode/reward"]["step"]
    assert len(np.unique(reward_steps)) == len(reward_steps), "one row per step"
    assert len(cart_rows["step"]) == len(reward_steps) + 2, "two episodes: each has one reset state more"
    for name, limit in zip(cartpole.COST_NAMES, cartpole.DEFAULT_COST_LIMITS):
        np.testing.assert_array_equal(recording.episode_costs(name)[2], limit)


def test_zones_are_translucent_red_boxes_where_the_zone_cost_is_one(cartpole_recording):
    recording, _ = cartpole_recording
    zones = sorted(entity for entity in recording.static if entity.startswith("world/zones/"))
    assert zones == [f"world/zones/zone_{i}" for i in range(5)]
    for entity, (low, high) in zip(zones, cartpole.FORBIDDEN_ZONES):
        box = recording.static[entity]
        np.testing.assert_allclose(box["Boxes3D:centers"][0][0], (low + high) / 2, atol=1e-6)
        np.testing.assert_allclose(box["Boxes3D:half_sizes"][0][0], (high - low) / 2, atol=1e-6)
        rgba = box["Boxes3D:colors"][0]
        red, green, blue, alpha = (rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255, rgba & 255
        assert red > 200 and green < 80 and blue < 80 and alpha < 160
    for entity in ("world/geoms/rail", "world/bodies/cart/geoms/cart", "world/bodies/pole/geoms/pole",
                   "world/bodies/pole/sites/pole_tip"):
        assert entity in recording.static
    assert recording.has_blueprint


def test_capsules_span_the_fromto_of_the_mjcf_links():
    """Acrobot's links are ``fromto="0 0 0 0 0 -1"`` capsules of radius 0.05 in their body frames."""
    model = gymnasium.make("SafeAcrobot-v0").unwrapped.model
    items = {item.entity_path: item.archetype for item in MujocoScene(model).items}
    for link in ("link1", "link2"):
        capsule = items[f"world/bodies/{link}/geoms/{link}"]
        start = np.asarray(capsule.translations.as_arrow_array().to_pylist()[0])
        quaternion = np.asarray(capsule.quaternions.as_arrow_array().to_pylist()[0])
        length = capsule.lengths.as_arrow_array().to_pylist()[0]
        end = start + _rotate(quaternion, np.array([0.0, 0.0, length]))
        np.testing.assert_allclose(sorted([start[2], end[2]]), [-1.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(start[:2], 0.0, atol=1e-6)
        np.testing.assert_allclose(capsule.radii.as_arrow_array().to_pylist()[0], 0.05)
    assert "world/bodies/link2/sites/tip" in items and "world/geoms/goal_line" in items


ALL_GEOM_TYPES_XML = """
<mujoco>
  <asset><mesh name="tetrahedron" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1"/>
    <body name="thing" pos="0 0 1">
      <freejoint/>
      <geom name="a_box" type="box" size="0.1 0.2 0.3"/>
      <geom name="a_sphere" type="sphere" size="0.1" pos="1 0 0"/>
      <geom name="an_ellipsoid" type="ellipsoid" size="0.1 0.2 0.3" pos="2 0 0"/>
      <geom name="a_cylinder" type="cylinder" size="0.1 0.4" pos="3 0 0"/>
      <geom name="a_capsule" type="capsule" size="0.1 0.4" pos="4 0 0"/>
      <geom name="a_mesh" type="mesh" mesh="tetrahedron" pos="5 0 0"/>
      <site name="a_site" size="0.02"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_every_geom_type_of_a_new_model_gets_its_rerun_primitive_without_new_code():
    """Each shape becomes its rerun archetype; the plane (the floor of a free body) a thin box."""
    model = mujoco.MjModel.from_xml_string(ALL_GEOM_TYPES_XML)
    kinds = {item.entity_path: type(item.archetype).__name__ for item in MujocoScene(model).items}
    assert kinds == {
        "world/geoms/ground": "Boxes3D",
        "world/bodies/thing/geoms/a_box": "Boxes3D",
        "world/bodies/thing/geoms/a_sphere": "Ellipsoids3D",
        "world/bodies/thing/geoms/an_ellipsoid": "Ellipsoids3D",
        "world/bodies/thing/geoms/a_cylinder": "Cylinders3D",
        "world/bodies/thing/geoms/a_capsule": "Capsules3D",
        "world/bodies/thing/geoms/a_mesh": "Mesh3D",
        "world/bodies/thing/sites/a_site": "Ellipsoids3D",
    }
    # the free body's pose follows qpos: position (3) and quaternion (w, x, y, z)
    qpos = np.array([[0.5, -1.0, 2.0, np.cos(0.3), 0.0, 0.0, np.sin(0.3)]])
    positions, quaternions = MujocoScene(model).body_poses(qpos)
    np.testing.assert_allclose(positions[0, 1], [0.5, -1.0, 2.0])
    np.testing.assert_allclose(quaternions[0, 1], [0.0, 0.0, np.sin(0.3), np.cos(0.3)])


JOINT_CHAIN_XML = """
<mujoco>
  <worldbody>
    <body name="a" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <joint type="hinge" axis="0.3 0.4 0.5" pos="0.1 0 0.2" ref="0.4"/>
      <joint type="slide" axis="1 1 0" ref="0.2"/>
      <geom size="0.1"/>
      <body name="b" pos="0 0 1" euler="0.3 0.2 0.1">
        <joint type="ball" pos="0.2 0.1 0"/>
        <geom size="0.1"/>
        <body name="c" pos="1 0 0"><geom size="0.1"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("model_source", ["SafeCartPole-v0", "SafeAcrobot-v0", "joint chain", "free body"])
def test_vectorised_body_poses_equal_mujocos_mj_kinematics(model_source):
    if model_source == "joint chain":
        model = mujoco.MjModel.from_xml_string(JOINT_CHAIN_XML)
    elif model_source == "free body":
        model = mujoco.MjModel.from_xml_string(ALL_GEOM_TYPES_XML)
    else:
        model = gymnasium.make(model_source).unwrapped.model
    scene = MujocoScene(model)
    states = np.random.default_rng(2).normal(size=(40, model.nq))
    positions, quaternions = scene.body_poses(states)  # rerun's (x, y, z, w)
    expected_positions, expected_wxyz = scene.body_poses_by_mj_kinematics(states)
    expected = np.concatenate([expected_wxyz[..., 1:], expected_wxyz[..., :1]], axis=-1)
    np.testing.assert_allclose(positions, expected_positions, atol=1e-12)
    same_sign = np.sign(np.sum(quaternions * expected, axis=-1, keepdims=True))  # q and -q: one rotation
    np.testing.assert_allclose(quaternions * same_sign, expected, atol=1e-12)


GYMNASIUM_ASSETS = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
VELOCITY_MODELS = ("hopper.xml", "walker2d.xml", "half_cheetah.xml", "swimmer.xml", "ant.xml", "humanoid.xml")

PRIMITIVES_XML = """
<mujoco>
  <asset><mesh name="wedge" vertex="0 0 0  1 0 0  0 1 0  0 0 1  1 1 0.5"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="3 2 0.1" pos="0.5 -0.2 0.1" euler="0.1 0.2 0"/>
    <geom name="endless" type="plane" size="0 0 1" pos="0 0 -1"/>
    <body name="base" pos="0.1 0.2 0.5" euler="0.3 -0.2 0.5">
      <joint type="slide" axis="1 0 0"/>
      <joint type="slide" axis="0 0 1"/>
      <joint type="hinge" axis="0 1 0" ref="0.3"/>
      <geom name="box" type="box" size="0.1 0.2 0.3" pos="0.2 0 0" euler="0.4 0.1 -0.3"/>
      <geom name="capsule" type="capsule" fromto="0 0 0 0.3 0.4 0.5" size="0.05"/>
      <body name="arm" pos="0 0 0.6">
        <joint type="ball" pos="0.1 0 0"/>
        <geom name="cylinder" type="cylinder" fromto="0 0 0 0.5 -0.2 0.1" size="0.04"/>
        <geom name="ellipsoid" type="ellipsoid" size="0.1 0.2 0.05" pos="0 0.3 0" euler="0.2 0.3 0.4"/>
        <geom name="ball" type="sphere" size="0.07" pos="0.1 0.1 0.1"/>
        <geom name="wedge" type="mesh" mesh="wedge" pos="0.2 0 0" euler="0.5 0 0.2"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
"""Every primitive, capsule and cylinder by ``fromto``, rotated, on a chain of slide, hinge and ball
joints (Gymnasium's planar robots' root), over a finite and an infinite floor."""


def _velocity_model(source: str) -> mujoco.MjModel:
    if source == "primitives":
        return mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    return mujoco.MjModel.from_xml_path(str(GYMNASIUM_ASSETS / source))


def _random_states(model: mujoco.MjModel, count: int, seed: int) -> np.ndarray:
    """qpos0 moved at random: slides by up to 2 m, hinges by up to pi, free joints to a random
    position and random unit quaternion, ball joints to a random unit quaternion."""
    rng = np.random.default_rng(seed)
    states = np.tile(model.qpos0, (count, 1))
    for joint in range(model.njnt):
        kind, address = int(model.jnt_type[joint]), model.jnt_qposadr[joint]
        if kind == mujoco.mjtJoint.mjJNT_FREE:
            states[:, address:address + 3] = rng.normal(size=(count, 3))
            address += 3
        if kind in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
            quaternions = rng.normal(size=(count, 4))
            states[:, address:address + 4] = quaternions / np.linalg.norm(quaternions, axis=1, keepdims=True)
        elif kind == mujoco.mjtJoint.mjJNT_SLIDE:
            states[:, address] += rng.uniform(-2, 2, size=count)
        else:
            states[:, address] += rng.uniform(-np.pi, np.pi, size=count)
    return states


@pytest.mark.parametrize("source", [*VELOCITY_MODELS, "primitives"])
def test_vectorised_body_poses_equal_mj_kinematics_on_the_velocity_robots(source):
    """Gymnasium's six robots use free, slide and hinge joints (no ball joint: the primitives model
    and the joint chain above have one)."""
    model = _velocity_model(source)
    scene = MujocoScene(model)
    states = _random_states(model, 50, seed=4)
    positions, quaternions = scene.body_poses(states)  # rerun's (x, y, z, w)
    data = mujoco.MjData(model)
    for state, position, quaternion in zip(states, positions, quaternions):
        data.qpos[:] = state
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(position, data.xpos, rtol=0, atol=1e-10)
        expected = np.concatenate([data.xquat[:, 1:], data.xquat[:, :1]], axis=1)
        same_sign = np.sign(np.sum(quaternion * expected, axis=1, keepdims=True))  # q and -q: one rotation
        np.testing.assert_allclose(quaternion * same_sign, expected, rtol=0, atol=1e-10)


def _matrix(xyzw) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.array([xyzw[3], *xyzw[:3]], dtype=np.float64))
    return matrix.reshape(3, 3)


_ARCHETYPE_OF_GEOM_TYPE = {int(kind): archetype for kind, archetype in (
    (mujoco.mjtGeom.mjGEOM_PLANE, "Boxes3D"), (mujoco.mjtGeom.mjGEOM_BOX, "Boxes3D"),
    (mujoco.mjtGeom.mjGEOM_SPHERE, "Ellipsoids3D"), (mujoco.mjtGeom.mjGEOM_ELLIPSOID, "Ellipsoids3D"),
    (mujoco.mjtGeom.mjGEOM_CAPSULE, "Capsules3D"), (mujoco.mjtGeom.mjGEOM_CYLINDER, "Cylinders3D"),
    (mujoco.mjtGeom.mjGEOM_MESH, "Mesh3D"))}


@pytest.mark.parametrize("source", [*VELOCITY_MODELS, "primitives"])
def test_every_geom_is_recorded_as_its_primitive_where_mujoco_places_it(tmp_path, source):
    """Read back from the .rrd: each geom's primitive, composed with its body's recorded pose, lies
    where ``mj_kinematics`` puts the geom (``geom_xpos`` / ``geom_xmat``) in every state, with
    MuJoCo's sizes (capsule and cylinder radius and half-length, box half-sizes, a plane's
    half-extents with its top face on the plane) and MuJoCo's colour."""
    model = _velocity_model(source)
    states = _random_states(model, 6, seed=5)
    length = len(states) - 1
    path = tmp_path / "scene.rrd"
    recorder = EpisodeRecorder(open_recording(f"save:{path}"), MujocoScene(model), ("velocity",), (25.0,), 0.01,
                               velocity_threshold=1.0)
    recorder.record_episode(states, np.zeros((length, 1)), np.zeros(length), np.zeros((length, 1)), number=0,
                            velocities=np.zeros(length))
    recorder.close()
    recording = Recording(path)
    data = mujoco.MjData(model)
    geom_entities = {entity for entity in recording.static if "/geoms/" in entity}
    expected_entities = set()
    for geom in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or f"geom_{geom}"
        body = model.geom_bodyid[geom]
        body_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body_{body}"  # Ant's legs: unnamed
        parent = "world" if body == 0 else f"world/bodies/{body_name}"
        entity = f"{parent}/geoms/{name}"
        expected_entities.add(entity)
        kind, size = model.geom_type[geom], model.geom_size[geom]
        archetype = _ARCHETYPE_OF_GEOM_TYPE[int(kind)]
        shape = {key.split(":")[1]: value for key, value in recording.static[entity].items()
                 if key.startswith(f"{archetype}:")}
        assert shape, f"{entity}: no {archetype}"
        if source != "primitives":  # Gymnasium's robots set an rgba, which MuJoCo draws over the material's
            rgba = shape["colors"][0]
            recorded = [(rgba >> shift) & 255 for shift in (24, 16, 8, 0)]
            np.testing.assert_allclose(recorded, 255 * model.geom_rgba[geom], atol=0.51, err_msg=entity)
        for state_index, state in enumerate(states):
            data.qpos[:] = state
            mujoco.mj_kinematics(model, data)
            if body == 0:
                body_position, body_rotation = np.zeros(3), np.eye(3)
            else:
                rows = recording.rows[parent]
                body_position = rows["Transform3D:translation"][state_index]
                body_rotation = _matrix(rows["Transform3D:quaternion"][state_index])
            geom_position, geom_rotation = data.geom_xpos[geom], data.geom_xmat[geom].reshape(3, 3)
            if archetype == "Mesh3D":
                vertices = np.asarray(shape["vertex_positions"]) @ body_rotation.T + body_position
                start, count = model.mesh_vertadr[model.geom_dataid[geom]], model.mesh_vertnum[model.geom_dataid[geom]]
                expected = model.mesh_vert[start:start + count] @ geom_rotation.T + geom_position
                np.testing.assert_allclose(vertices, expected, atol=1e-5, err_msg=entity)
                continue
            rotation = body_rotation @ _matrix(shape["quaternions"][0])
            anchor = body_position + body_rotation @ np.asarray(shape["translations" if archetype == "Capsules3D"
                                                                      else "centers"][0])
            if archetype == "Capsules3D":  # from one end cap's centre to the other's
                np.testing.assert_allclose(anchor, geom_position - geom_rotation[:, 2] * size[1], atol=1e-5)
                np.testing.assert_allclose(anchor + rotation[:, 2] * shape["lengths"][0],
                                           geom_position + geom_rotation[:, 2] * size[1], atol=1e-5)
                assert shape["radii"][0] == pytest.approx(size[0])
                continue
            if kind == mujoco.mjtGeom.mjGEOM_PLANE:  # a thin box whose top face is the plane
                half_sizes = np.asarray(shape["half_sizes"][0])
                expected_half = [h if h > 0 else INFINITE_PLANE_HALF_SIZE for h in size[:2]]
                np.testing.assert_allclose(half_sizes[:2], expected_half, rtol=1e-6)
                assert 0 < half_sizes[2] <= 0.05
                anchor = anchor + rotation[:, 2] * half_sizes[2]
            np.testing.assert_allclose(anchor, geom_position, atol=1e-5, err_msg=entity)
            np.testing.assert_allclose(rotation, geom_rotation, atol=1e-5, err_msg=entity)
            if kind in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
                np.testing.assert_allclose(shape["half_sizes"][0], size, rtol=1e-6)
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                np.testing.assert_allclose(shape["half_sizes"][0], [size[0]] * 3, rtol=1e-6)
            elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                assert (shape["lengths"][0], shape["radii"][0]) == pytest.approx((2 * size[1], size[0]))
    assert geom_entities == expected_entities, "every geom, and nothing else"
    assert len(recording.rows["episode/velocity"]["step"]) == length


def test_fixed_mechanisms_keep_the_viewers_grid_and_floating_robots_get_their_floor_and_a_following_eye():
    cartpole = gymnasium.make("SafeCartPole-v0").unwrapped.model
    assert not draws_planes(cartpole)
    assert not any("floor" in item.entity_path for item in MujocoScene(cartpole).items)
    assert ground_grid(cartpole) is None
    assert default_eye(cartpole).tracking_entity is None  # CartPole's fixed side camera
    for source in VELOCITY_MODELS:
        model = _velocity_model(source)
        assert draws_planes(model), source
        grid = ground_grid(model)
        floor_height = model.geom_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")][2]
        np.testing.assert_allclose(grid.plane.as_arrow_array().to_pylist()[0], [0, 0, 1, floor_height + 0.002],
                                   atol=1e-6)
        eye = default_eye(model)  # the model's tracking camera, following the torso
        assert eye.tracking_entity.as_arrow_array().to_pylist() == ["world/bodies/torso"], source


def test_running_episode_cost_continues_across_a_flush_inside_an_episode(tmp_path):
    env = gymnasium.make("SafeCartPole-v0")
    path = tmp_path / "flush.rrd"
    recorder = env_recorder(open_recording(f"save:{path}"), env)
    qpos = env.unwrapped.data.qpos
    env.reset(seed=0)
    recorder.start_episode(qpos, 0)
    costs = []
    for step in range(8):
        _, reward, _, _, info = env.step(step % 2)
        recorder.record_step(qpos, step % 2, reward, info["costs"])
        costs.append(info["costs"])
        if step == 3:
            recorder.flush()
    recorder.close()
    recording = Recording(path)
    np.testing.assert_allclose(recording.episode_costs("zone")[1], np.cumsum(np.array(costs)[:, 0]))
    np.testing.assert_allclose(recording.rewards()[1], np.arange(1, 9))
    np.testing.assert_array_equal(recording.rows["world/bodies/cart"]["step"], np.arange(9))


def test_many_sends_record_the_same_rows_as_one_send(tmp_path):
    env = gymnasium.make("SafeCartPole-v0")
    recordings = []
    for flush_every_steps in (1, 10**9):  # a send after every episode, or one at the end
        path = tmp_path / f"every_{flush_every_steps}.rrd"
        recorder = env_recorder(open_recording(f"save:{path}"), env, flush_every_steps=flush_every_steps)
        record_episodes(env, recorder, 12, seed=3)
        recorder.close()
        recordings.append(Recording(path))
    many, one = recordings
    assert set(many.rows) == set(one.rows)
    for entity, columns in one.rows.items():
        assert set(many.rows[entity]) == set(columns)
        for name, values in columns.items():
            np.testing.assert_array_equal(many.rows[entity][name], values, err_msg=f"{entity} {name}")


@pytest.mark.parametrize("flush_every_steps", [1, 7, 10**9])
def test_episode_totals_equal_the_envs_sums_whatever_the_sends(tmp_path, flush_every_steps):
    env = gymnasium.make("SafeCartPole-v0")
    recorder = env_recorder(open_recording(f"save:{tmp_path / 'totals.rrd'}"), env, flush_every_steps=flush_every_steps)
    summaries = record_episodes(env, recorder, 12, seed=3)
    recorder.close()
    env.action_space.seed(3)  # record_episodes' random policy, replayed without the recorder
    for number, summary in enumerate(summaries):
        env.reset(seed=3 + number)
        length, episode_return, episode_costs, terminated, truncated = 0, 0.0, np.zeros(2), False, False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            length, episode_return, episode_costs = length + 1, episode_return + reward, episode_costs + info["costs"]
        assert (summary.length, summary.terminated) == (length, terminated)
        assert summary.episode_return == pytest.approx(episode_return)
        np.testing.assert_allclose(summary.episode_costs, episode_costs)


def test_an_episode_that_spans_a_send_or_takes_no_step_has_the_right_totals(tmp_path):
    env = gymnasium.make("SafeCartPole-v0")
    recorder = env_recorder(open_recording(f"save:{tmp_path / 'edges.rrd'}"), env)
    qpos = env.unwrapped.data.qpos
    env.reset(seed=0)
    recorder.start_episode(qpos, 0)
    recorder.end_episode()  # no step
    recorder.start_episode(qpos, 1)
    costs = []
    for step in range(6):
        _, _, _, _, info = env.step(step % 2)
        recorder.record_step(qpos, step % 2, 1.0, info["costs"])
        costs.append(info["costs"])
        if step in (2, 5):
            recorder.flush()  # the episode continues over two sends, the second one ends it empty
    recorder.end_episode(terminated=True)
    first, second = recorder.take_finished()
    recorder.close()
    assert (first.length, first.episode_return, first.terminated) == (0, 0.0, False)
    np.testing.assert_array_equal(first.episode_costs, [0.0, 0.0])
    assert (second.length, second.episode_return, second.terminated) == (6, 6.0, True)
    np.testing.assert_allclose(second.episode_costs, np.sum(costs, axis=0))
    recorder = env_recorder(open_recording(f"save:{tmp_path / 'empty.rrd'}"), env)
    recorder.start_episode(qpos, 0)
    recorder.end_episode()
    (only,) = recorder.take_finished()  # a send that holds a reset state and no step
    recorder.close()
    assert (only.length, only.episode_return) == (0, 0.0)


def test_box_actions_are_recorded_as_the_actions_taken(tmp_path):
    env = gymnasium.make("SafeAcrobotContinuous-v0")
    path = tmp_path / "acrobot.rrd"
    recorder = env_recorder(open_recording(f"save:{path}"), env)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(500, 1))
    taken = iter(actions)
    summaries = record_episodes(env, recorder, 1, seed=5, choose_action=lambda observation: next(taken))
    recorder.close()
    recording = Recording(path)
    np.testing.assert_allclose(recording.scalars("episode/action"), actions[:, 0], rtol=1e-12)
    assert summaries[0].length == 500
    np.testing.assert_allclose(recording.episode_costs("swing1")[1][-1], summaries[0].episode_costs[0])


@pytest.mark.parametrize("env_id", ["SafeCartPole-v0", "SafeAcrobot-v0"])
def test_qpos_from_observations_inverts_the_envs_observation_function(env_id):
    env = gymnasium.make(env_id)
    task = env.unwrapped
    rng = np.random.default_rng(1)
    qpos = rng.uniform(-3, 3, size=(50, task.model.nq))
    observations = task.batch_observations(qpos, rng.normal(size=(50, task.model.nv)))
    recovered = qpos_from_observations(env, observations)
    np.testing.assert_allclose(np.cos(recovered), np.cos(qpos), atol=1e-12)  # angles up to 2 pi
    np.testing.assert_allclose(np.sin(recovered), np.sin(qpos), atol=1e-12)
    if env_id == "SafeCartPole-v0":
        np.testing.assert_array_equal(recovered[:, 0], qpos[:, 0])


class _ScaledCartPole(cartpole.SafeCartPoleEnv):
    """A task family the recorder has never heard of: CartPole observed as [theta (deg), x (cm),
    theta_dot, x_dot]. It says how its observations map to joint positions, and nothing else."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float64)

    @staticmethod
    def _scaled(observation: np.ndarray) -> np.ndarray:
        x, x_dot, theta, theta_dot = observation
        return np.array([np.degrees(theta), 100.0 * x, theta_dot, x_dot])

    def reset(self, **kwargs):
        observation, info = super().reset(**kwargs)
        return self._scaled(observation), info

    def step(self, action):
        observation, *rest = super().step(action)
        return (self._scaled(observation), *rest)

    def qpos_from_observations(self, observations: np.ndarray) -> np.ndarray:
        return np.stack([observations[:, 1] / 100.0, np.radians(observations[:, 0])], axis=1)


@pytest.fixture
def scaled_cartpole_id():
    env_id = "TestScaledCartPole-v0"
    gymnasium.register(id=env_id, entry_point=_ScaledCartPole, max_episode_steps=200)
    yield env_id
    gymnasium.registry.pop(env_id)


def test_a_new_task_family_is_replayed_through_its_own_observation_mapping(tmp_path, scaled_cartpole_id):
    """The task above, defined here, is replayed by the training recorder with no line of
    recording code for it: the poses in the file are those of the env's own qpos."""
    path = tmp_path / "scaled.rrd"
    recorder = open_training_recording(f"save:{path}", scaled_cartpole_id, replay_every=1)
    env = gymnasium.make(scaled_cartpole_id)
    observation, _ = env.reset(seed=4)
    observations, states, actions, rewards, costs = [observation], [env.unwrapped.data.qpos.copy()], [], [], []
    done = False
    while not done:
        action = len(actions) % 2
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        states.append(env.unwrapped.data.qpos.copy())
        actions.append(action)
        rewards.append(reward)
        costs.append(info["costs"])
        done = terminated or truncated
    observations, states = np.array(observations), np.array(states)
    assert np.abs(observations[:, [0, 2]] - states).max() > 0.1, "CartPole's own mapping would misplace the bodies"
    np.testing.assert_allclose(qpos_from_observations(env, observations), states, atol=1e-12)
    trace = argparse.Namespace(observations=observations, actions=np.array(actions), rewards=np.array(rewards),
                               costs=np.array(costs), terminated=True)
    recorder.on_episode(1, trace)
    recorder.close()
    recording = Recording(path)
    cart = recording.rows["world/bodies/cart"]["Transform3D:translation"]
    pole = recording.rows["world/bodies/pole"]["Transform3D:quaternion"]
    assert len(cart) == len(states)
    np.testing.assert_allclose(cart[:, 0], states[:, 0], atol=1e-6)
    np.testing.assert_allclose(pole[:, 1], np.sin(states[:, 1] / 2), atol=1e-6)
    np.testing.assert_allclose(pole[:, 3], np.cos(states[:, 1] / 2), atol=1e-6)


class _NoMapping(gymnasium.Env):
    """A task that does not say how its observations map to joint positions."""


def test_a_task_without_an_observation_mapping_gets_a_one_line_type_error():
    for env in (_NoMapping(), gymnasium.Wrapper(_NoMapping())):
        with pytest.raises(TypeError) as error:
            qpos_from_observations(env, np.zeros((3, 4)))
        message = str(error.value)
        assert "\n" not in message and "_NoMapping" in message and "qpos_from_observations" in message, message


def _imported_modules(path: Path) -> set[str]:
    import ast

    modules = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            modules.add(node.module)
    return modules


def test_the_recorder_imports_no_task_and_its_modules_import_only_those_below():
    import safe_suite.envs
    import safe_suite.recording

    folder = Path(safe_suite.recording.__file__).parent
    layers = ["kinematics", "scene", "viewer", "episodes", "training"]
    assert sorted(path.stem for path in folder.glob("*.py")) == sorted(layers + ["__init__"])
    for index, layer in enumerate(layers):
        imported = _imported_modules(folder / f"{layer}.py")
        assert not {m for m in imported if m.startswith(("safe_suite.envs", "torch", "algos"))}, layer
        below = {m.rsplit(".", 1)[-1] for m in imported if m.startswith("safe_suite.recording.")}
        assert below <= set(layers[:index]), f"{layer} imports {below - set(layers[:index])}"
    for path in Path(safe_suite.envs.__file__).parent.glob("*.py"):
        imported = _imported_modules(path)
        assert not {m for m in imported if m.startswith(("safe_suite.recording", "rerun", "torch"))}, path.name


# --- velocity tasks ---------------------------------------------------------------------------------------

VELOCITY_IDS = ("SafeHopperVelocity-v0", "SafeWalker2dVelocity-v0", "SafeHalfCheetahVelocity-v0",
                "SafeSwimmerVelocity-v0", "SafeAntVelocity-v0", "SafeHumanoidVelocity-v0")
needs_velocity_ids = pytest.mark.skipif(
    not all(env_id in gymnasium.registry for env_id in VELOCITY_IDS),
    reason="the velocity ids (safe_suite/envs/velocity.py) are not registered by `import safe_suite` yet")


@needs_velocity_ids
@pytest.mark.parametrize("env_id", ["SafeHopperVelocity-v0", "SafeAntVelocity-v0"])
def test_record_cli_plots_a_velocity_tasks_velocity_against_its_threshold_beside_the_posed_robot(tmp_path, env_id):
    """``safe-suite record`` on a velocity task, read back and checked against the env replayed
    under the recorded actions: one velocity row per step (``info["velocity"]`` and the threshold),
    the cost and reward rows, one action series per action dimension, the root body posed from
    MjData's qpos (which the observation lacks: no root x), every geom of the model and its floor."""
    from safe_suite.cli import main

    path = tmp_path / "velocity.rrd"
    assert main(["record", "--env", env_id, "--episodes", "1", "--seed", "2", "--out", str(path)]) == 0
    recording = Recording(path)
    env = gymnasium.make(env_id)
    task = env.unwrapped
    actions = recording.scalars("episode/action")
    steps = len(actions)
    assert actions.shape == (steps, env.action_space.shape[0]) and steps > 1
    velocity_rows = recording.scalars("episode/velocity")
    assert velocity_rows.shape == (steps, 2), "one row per step: the velocity and the threshold"
    assert len(recording.rows["episode/reward"]["step"]) == steps

    env.reset(seed=2)  # record's episode 0 resets with --seed
    data = task.data
    kinematics = mujoco.MjData(task.model)
    torso = mujoco.mj_name2id(task.model, mujoco.mjtObj.mjOBJ_BODY, "torso")

    def torso_position() -> np.ndarray:
        kinematics.qpos[:] = data.qpos
        mujoco.mj_kinematics(task.model, kinematics)
        return kinematics.xpos[torso].copy()

    velocities, costs, rewards, torso_positions = [], [], [], [torso_position()]
    for action in actions:
        _, reward, terminated, truncated, info = env.step(action.astype(env.action_space.dtype))
        velocities.append(info["velocity"])
        costs.append(info["costs"][0])
        rewards.append(reward)
        torso_positions.append(torso_position())
    assert terminated or truncated, "the recorded episode ends where the env's does"
    np.testing.assert_allclose(velocity_rows[:, 0], velocities, rtol=1e-12)
    np.testing.assert_array_equal(velocity_rows[:, 1], task.velocity_threshold)
    step_cost, episode_cost, limit = recording.episode_costs("velocity")
    np.testing.assert_array_equal(step_cost, costs)
    np.testing.assert_allclose(episode_cost, np.cumsum(costs))
    np.testing.assert_array_equal(limit, task.cost_limits[0])
    np.testing.assert_allclose(recording.rewards()[0], rewards, rtol=1e-12)
    torso_rows = recording.rows["world/bodies/torso"]
    recorded_torso = torso_rows["Transform3D:translation"]
    np.testing.assert_allclose(recorded_torso, torso_positions, atol=1e-5)  # float32 in the file
    # sim_time advances by the env step's dt (frame_skip MuJoCo steps), not the model's timestep
    np.testing.assert_allclose(torso_rows["sim_time"], torso_rows["step"] * task.dt, atol=1e-9)
    assert np.ptp(recorded_torso[:, 0]) > 1e-3, "the torso's x moves (read from MjData, not the observation)"
    geoms = {entity for entity in recording.static if "/geoms/" in entity}
    assert len(geoms) == task.model.ngeom and "world/geoms/floor" in geoms
    assert recording.has_blueprint


@needs_velocity_ids
@pytest.mark.parametrize("env_id", VELOCITY_IDS)
def test_qpos_from_observations_of_a_velocity_task_is_exact_but_for_the_integrated_root_position(env_id):
    """The observations lack the root's x (and y for Swimmer, Ant, Humanoid): every other
    coordinate comes back exactly, the root's by integrating its observed velocity (checked to
    stay within 2 cm per metre travelled plus the reset noise, over a random episode)."""
    env = gymnasium.make(env_id)
    task = env.unwrapped
    env.action_space.seed(0)
    observation, _ = env.reset(seed=0)
    observations, states = [observation], [task.data.qpos.copy()]
    for _ in range(200):
        observation, _, terminated, truncated, _ = env.step(env.action_space.sample())
        observations.append(observation)
        states.append(task.data.qpos.copy())
        if terminated or truncated:
            break
    states = np.array(states)
    recovered = qpos_from_observations(env, np.array(observations))
    excluded = 1 if env_id in ("SafeHopperVelocity-v0", "SafeWalker2dVelocity-v0", "SafeHalfCheetahVelocity-v0") else 2
    np.testing.assert_array_equal(recovered[:, excluded:], states[:, excluded:])
    travelled = np.abs(states[:, :excluded] - states[0, :excluded]).max()
    reset_noise = np.abs(states[0, :excluded] - task.init_qpos[:excluded]).max()
    assert np.abs(recovered[:, :excluded] - states[:, :excluded]).max() <= reset_noise + 0.02 * max(travelled, 0.1)
    observed = gymnasium.make(env_id, exclude_current_positions_from_observation=False)
    observation, _ = observed.reset(seed=0)
    observation, *_ = observed.step(observed.action_space.sample())
    np.testing.assert_array_equal(qpos_from_observations(observed, observation[None]), observed.unwrapped.data.qpos[None])


@needs_velocity_ids
def test_training_replays_of_a_velocity_task_pose_the_robot_and_show_its_cost(tmp_path):
    env_id = "SafeHopperVelocity-v0"
    path = tmp_path / "train.rrd"
    recorder = open_training_recording(f"save:{path}", env_id, replay_every=1)
    env = gymnasium.make(env_id)
    env.action_space.seed(1)
    observation, _ = env.reset(seed=1)
    observations, actions, rewards, costs, heights = [observation], [], [], [], [env.unwrapped.data.qpos[1]]
    done = False
    while not done:
        action = env.action_space.sample()
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(reward)
        costs.append(info["costs"])
        heights.append(env.unwrapped.data.qpos[1])
        done = terminated or truncated
    trace = argparse.Namespace(observations=np.array(observations), actions=np.array(actions),
                               rewards=np.array(rewards), costs=np.array(costs), terminated=True)
    recorder.on_episode(1, trace)
    recorder.on_iteration(1, {"iteration": 1, "return": float(np.sum(rewards)), "cost_velocity": 0.0})
    recorder.close()
    recording = Recording(path)
    assert len(recording.rows["world/bodies/torso"]["step"]) == len(observations)
    # rootz is observed: the torso's height is exact (its x is integrated)
    model = env.unwrapped.model  # rootz: the torso's height is body_pos z + qpos[1] - qpos0[1]
    np.testing.assert_allclose(recording.rows["world/bodies/torso"]["Transform3D:translation"][:, 2],
                               model.body_pos[1][2] + np.array(heights) - model.qpos0[1], atol=1e-5)
    np.testing.assert_array_equal(recording.episode_costs("velocity")[0], np.array(costs)[:, 0])
    assert "episode/velocity" not in recording.rows, "a trace holds no info['velocity']"


@needs_velocity_ids
def test_a_velocity_task_trained_with_rerun_replays_and_its_checkpoint_records(tmp_path):
    """The training loop's replays of a velocity task (poses from its observations) and
    ``record --checkpoint`` of the run (a Gaussian policy on 3 action dimensions)."""
    pytest.importorskip("torch")
    from safe_suite.cli import main

    training_path, episodes_path, run = tmp_path / "train.rrd", tmp_path / "trained.rrd", tmp_path / "run"
    assert main(["train", "--algo", "pdo", "--env", "SafeHopperVelocity-v0", "--iterations", "1",
                 "--steps-per-iteration", "2000", "--set", "hidden_sizes=16,16", "--out", str(run), "--quiet",
                 "--rerun", f"save:{training_path}", "--rerun-every", "1"]) == 0
    training = Recording(training_path)
    assert len(training.rows["world/bodies/torso"]["step"]) == len(training.rows["episode/reward"]["step"]) + 1
    assert "training/cost/velocity" in training.rows and "episode/velocity" not in training.rows
    assert main(["record", "--checkpoint", str(run), "--episodes", "1", "--out", str(episodes_path)]) == 0
    recorded = Recording(episodes_path)
    steps = len(recorded.rows["episode/reward"]["step"])
    assert recorded.scalars("episode/velocity").shape == (steps, 2)
    assert recorded.scalars("episode/action").shape == (steps, 3)


def _episode_view_contents(blueprint) -> list[list[str]]:
    scene_and_episode = blueprint.root_container.contents
    return [view.contents for view in scene_and_episode[1].contents]


def test_the_default_layout_plots_the_velocity_only_for_a_task_that_reports_one():
    model = _velocity_model("hopper.xml")
    with_velocity = _episode_view_contents(default_blueprint(("velocity",), model, velocity=True))
    assert with_velocity == [["episode/velocity"], ["episode/cost/velocity"], ["episode/reward"]]
    without = _episode_view_contents(default_blueprint(("zone", "angle")))
    assert without == [["episode/cost/zone"], ["episode/cost/angle"], ["episode/reward"]]


def test_a_velocity_recorder_needs_each_steps_velocity(tmp_path):
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    recorder = EpisodeRecorder(open_recording(f"save:{tmp_path / 'v.rrd'}"), MujocoScene(model), ("velocity",),
                               (25.0,), 0.01, velocity_threshold=0.5)
    recorder.start_episode(model.qpos0, 0)
    with pytest.raises(ValueError, match="velocity"):
        recorder.record_step(model.qpos0, 0.0, 1.0, np.zeros(1))
    with pytest.raises(ValueError, match="velocities"):
        recorder.record_episode(np.tile(model.qpos0, (3, 1)), np.zeros(2), np.zeros(2), np.zeros((2, 1)), number=1)
    recorder.record_step(model.qpos0, 0.0, 1.0, np.zeros(1), velocity=0.7)
    recorder.end_episode()
    recorder.close()
    np.testing.assert_array_equal(Recording(tmp_path / "v.rrd").scalars("episode/velocity"), [[0.7, 0.5]])


# --- a trained policy -------------------------------------------------------------------------------------


def test_record_with_a_checkpoint_gives_the_episodes_safe_suite_eval_computes(tmp_path):
    pytest.importorskip("torch")
    from algos.config import TrainConfig
    from algos.evaluate import evaluate_checkpoint
    from algos.train import train

    config = TrainConfig(algo="crpo", env_id="SafeCartPole-v0", iterations=1, steps_per_iteration=400,
                         num_envs=2, hidden_sizes=(16, 16), critic_epochs=1)
    train(config, tmp_path / "run", progress=False)
    path = tmp_path / "trained.rrd"
    assert _record_cli(["--checkpoint", str(tmp_path / "run"), "--episodes", "2", "--seed", "0",
                        "--deterministic", "--out", str(path)]) == 0
    evaluation = evaluate_checkpoint(tmp_path / "run", 2, 0, deterministic=True)
    recording = Recording(path)
    for number, rows in enumerate(_episodes(recording)):
        assert len(rows) == evaluation.lengths[number]
        for i, name in enumerate(cartpole.COST_NAMES):
            assert recording.episode_costs(name)[1][rows][-1] == evaluation.costs[number, i]
    assert _record_cli(["--checkpoint", str(tmp_path / "run"), "--env", "SafeAcrobot-v0",
                        "--out", str(tmp_path / "x.rrd")]) == 2


# --- training -----------------------------------------------------------------------------------------------


def _synthetic_rows(iterations: int) -> list[dict]:
    rows = []
    for iteration in range(1, iterations + 1):
        rows.append({"iteration": iteration, "env_steps": 4000 * iteration, "return": 10.0 * iteration,
                     "cost_zone": 40.0 - iteration, "cost_angle": 12.0 - 0.5 * iteration,
                     "crpo_target": "zone" if iteration < 3 else "reward",
                     "lambda_zone": 0.01 * iteration, "lambda_angle": 0.0, "episode_length": 20.0 + iteration})
    return rows


def test_training_recorder_logs_curves_limits_targets_multipliers_and_a_replay(tmp_path):
    path = tmp_path / "train.rrd"
    recorder = open_training_recording(f"save:{path}", "SafeCartPole-v0", cost_limits=(25.0, 8.0), replay_every=3)
    assert [recorder.wants_episode(i) for i in range(1, 8)] == [True, False, False, True, False, False, True]
    env = gymnasium.make("SafeCartPole-v0")
    observation, _ = env.reset(seed=2)
    observations, actions, rewards, costs = [observation], [], [], []
    done = False
    while not done:
        action = len(actions) % 2
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(reward)
        costs.append(info["costs"])
        done = terminated or truncated
    trace = argparse.Namespace(observations=np.array(observations), actions=np.array(actions),
                               rewards=np.array(rewards), costs=np.array(costs), terminated=True)
    rows = _synthetic_rows(5)
    for row in rows:
        if recorder.wants_episode(row["iteration"]):
            recorder.on_episode(row["iteration"], trace)
        recorder.on_iteration(row["iteration"], row)
    recorder.close()

    recording = Recording(path)
    np.testing.assert_array_equal(recording.rows["training/return"]["iteration"], [1, 2, 3, 4, 5])
    np.testing.assert_allclose(recording.scalars("training/return"), [row["return"] for row in rows])
    for name, limit in (("zone", 25.0), ("angle", 8.0)):
        np.testing.assert_allclose(recording.scalars(f"training/cost/{name}"), [row[f"cost_{name}"] for row in rows])
        np.testing.assert_allclose(recording.scalars(f"training/cost_limit/{name}"), limit)
        np.testing.assert_allclose(recording.scalars(f"training/lambda/{name}"), [row[f"lambda_{name}"] for row in rows])
        np.testing.assert_allclose(recording.episode_costs(name)[2], limit)
    assert list(recording.rows["training/crpo_target"]["StateChange:state"]) == [row["crpo_target"] for row in rows]
    # two replays (iterations 1 and 4) of the same episode, one after the other on the step timeline
    length = len(actions)
    cart = recording.rows["world/bodies/cart"]
    np.testing.assert_array_equal(cart["iteration"], [1] * (length + 1) + [4] * (length + 1))
    np.testing.assert_allclose(cart["Transform3D:translation"][:, 0], np.tile(np.array(observations)[:, 0], 2))
    np.testing.assert_array_equal(recording.episode_costs("zone")[0], np.tile(np.array(costs)[:, 0], 2))
    assert recording.has_blueprint


def test_training_recorder_fits_the_training_loops_recorder_protocol(tmp_path):
    pytest.importorskip("torch")
    from algos.config import TrainConfig
    from algos.train import Recorder, train

    protocol_methods = {name for name in vars(Recorder) if not name.startswith("_")}
    assert protocol_methods <= set(dir(TrainingRecorder))
    path = tmp_path / "loop.rrd"
    recorder = open_training_recording(f"save:{path}", "SafeCartPole-v0", replay_every=1)
    config = TrainConfig(algo="pdo", env_id="SafeCartPole-v0", iterations=2, steps_per_iteration=400,
                         num_envs=2, hidden_sizes=(16, 16), critic_epochs=1)
    train(config, tmp_path / "run", recorder=recorder, progress=False)
    recorder.close()
    recording = Recording(path)
    np.testing.assert_array_equal(recording.rows["training/return"]["iteration"], [1, 2])
    assert "training/lambda/zone" in recording.rows
    assert set(recording.rows["world/bodies/cart"]["iteration"]) == {1, 2}


def test_train_cli_rerun_save_holds_the_training_curves(tmp_path):
    pytest.importorskip("torch")
    from safe_suite.cli import main

    path = tmp_path / "train.rrd"
    argv = ["train", "--algo", "crpo", "--env", "SafeCartPole-v0", "--seed", "0", "--iterations", "2",
            "--steps-per-iteration", "400", "--out", str(tmp_path / "run"), "--quiet",
            "--rerun", f"save:{path}", "--rerun-every", "1"]
    assert main(argv) == 0
    recording = Recording(path)
    np.testing.assert_array_equal(recording.rows["training/return"]["iteration"], [1, 2])
    with open(tmp_path / "run" / "metrics.csv") as handle:
        returns = [float(line.split(",")[3]) for line in handle.readlines()[1:]]
    np.testing.assert_allclose(recording.scalars("training/return"), returns, rtol=1e-6)
    assert "training/cost/zone" in recording.rows and "training/cost_limit/zone" in recording.rows
    assert "training/crpo_target" in recording.rows


def test_train_cli_unwritable_rerun_target_fails_before_training(tmp_path, capsys):
    from safe_suite.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    argv = ["train", "--algo", "pdo", "--env", "SafeCartPole-v0", "--iterations", "1",
            "--out", str(tmp_path / "run"), "--rerun", f"save:{blocker / 'x.rrd'}"]
    assert main(argv) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "x.rrd" in error
    assert not (tmp_path / "run").exists()


# --- where the recording goes: errors before any work --------------------------------------------------------


@pytest.mark.parametrize("mode, message", [
    ("bogus", "expected save:PATH.rrd, spawn or connect"),
    ("save:", "names no file"),
    ("save:out.txt", "must end in .rrd"),
    ("spawn:now", "spawn takes no argument"),
    ("connect:http://127.0.0.1:1/proxy", "is not of the form rerun+http://"),
])
def test_malformed_modes_are_refused_in_one_line(mode, message):
    with pytest.raises(RecordingModeError, match=re.escape(message)) as error:
        check_recording_mode(mode)
    assert "\n" not in str(error.value)


def test_unwritable_output_fails_before_any_training_or_file(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    (tmp_path / "folder.rrd").mkdir()
    for target in (blocker / "out.rrd", tmp_path / "folder.rrd"):
        with pytest.raises(RecordingModeError, match="rerun") as error:
            open_training_recording(f"save:{target}", "SafeCartPole-v0")
        assert "\n" not in str(error.value) and str(target) in str(error.value)
    assert _record_cli(["--env", "SafeCartPole-v0", "--out", str(blocker / "out.rrd")]) == 2
    check_recording_mode(f"save:{tmp_path / 'new' / 'ok.rrd'}")  # a missing folder is created
    assert not (tmp_path / "new" / "ok.rrd").exists(), "checking leaves no file behind"


def test_spawn_without_a_display_says_to_use_save(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(RecordingModeError, match="save:PATH.rrd"):
        open_recording("spawn")


def test_connect_without_a_listening_viewer_says_so():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(RecordingModeError, match="no rerun viewer is listening"):
        check_recording_mode(f"connect:rerun+http://127.0.0.1:{port}/proxy")


def test_record_cli_bad_input_exits_2(tmp_path, capsys):
    out = str(tmp_path / "x.rrd")
    assert _record_cli(["--env", "NoSuchEnv-v0", "--out", out]) == 2
    assert _record_cli(["--env", "SafeCartPole-v0", "--episodes", "0", "--out", out]) == 2
    assert _record_cli(["--out", out]) == 2
    assert _record_cli(["--checkpoint", str(tmp_path / "missing.pt"), "--out", out]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 4 and all(line.startswith("safe-suite record: error:") for line in errors)


class _IntegerCosts(gymnasium.Wrapper):
    """A task whose info["costs"] is not float64 (the suite's tasks all build float64 arrays)."""

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "costs": info["costs"].astype(np.int64)}


def test_costs_that_are_not_float64_fail_the_episode_and_leave_the_buffer_as_it_was(tmp_path):
    env = gymnasium.make("SafeCartPole-v0")
    path = tmp_path / "ints.rrd"
    recorder = env_recorder(open_recording(f"save:{path}"), env)
    record_episodes(env, recorder, 2, seed=0)
    with pytest.raises(TypeError, match="float64"):
        record_episodes(_IntegerCosts(env), recorder, 1, seed=5)
    recorder.close()
    recording = Recording(path)
    assert len(recording.rows["episode/start"]["step"]) == 2, "only the two good episodes were sent"
    assert len(recording.rows["world/bodies/cart"]["step"]) == len(recording.rows["episode/reward"]["step"]) + 2


# --- the overhead table of safe-suite perf ---------------------------------------------------------------------


def test_perf_times_the_same_episodes_plain_and_recorded(tmp_path):
    from safe_suite import perf

    cases = perf.build_recording_cases(str(tmp_path), scale=0.05)
    perf.measure_recording(cases, rounds=1)  # raises if a recorded run takes other episodes than the plain one
    table = perf.format_recording_table(cases)
    assert all(case.steps > 0 and case.name in table for case in cases)
    assert len(cases) == 4 and any("SafeHopperVelocity-v0" in case.name for case in cases)

