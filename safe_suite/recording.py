"""Rerun recordings of the suite's MuJoCo tasks: the MJCF scene, episodes and training curves.

Layer 1: this module knows the envs and rerun-sdk, never torch or ``algos``. The training loop
(``algos.train``) takes an optional recorder object; :class:`TrainingRecorder` is one.

The scene is built from the compiled ``MjModel`` alone, so a new model needs no drawing code:
every geom becomes the rerun primitive of its type (box, capsule, cylinder, sphere / ellipsoid,
mesh) in its body's frame, every site a small shape of its type, and each moving body gets one
pose (``Transform3D``) per state. Planes (the floor) are left to the viewer's ground grid. World geoms whose name starts with
``zone`` are the forbidden zones and are drawn as translucent red boxes.

Entity paths (``<name>`` is the MJCF name, ``geom_<id>`` when unnamed)::

    world                                   z-up view coordinates
    world/zones/<geom>                      forbidden zones (static)
    world/geoms/<geom>, world/sites/<site>  the other world geoms and sites: rail, goal line (static)
    world/bodies/<body>                     the body's pose in the world, one row per state
    world/bodies/<body>/geoms/<geom>        its geoms, in the body frame (static)
    world/bodies/<body>/sites/<site>        its sites (e.g. pole_tip, tip)
    episode/start                           "episode <n>" at each episode's reset state
    episode/action                          the action of each step (one series per action dimension)
    episode/reward, episode/return          the step's reward and the running episode return
    episode/cost/<name>                     each cost of the step (``info["costs"]``)
    episode/cost_total/<name>               the running (undiscounted) episode cost
    episode/cost_limit/<name>               the limit d_i, a constant line (a row at each episode's
                                            first and last step)
    training/return                         per iteration (``metrics.csv``'s ``return``)
    training/cost/<name>, training/cost_limit/<name>
    training/crpo_target                    CRPO's step target: "reward" or the constraint's name
    training/lambda/<name>                  PDO's multipliers
    training/episode_length

Timelines: ``step`` counts states over the whole recording (an episode's reset state is one
step, each env step one more, and the next episode follows on); ``sim_time`` is ``step`` times
the control timestep (playback at the simulation's speed); ``iteration`` numbers training
iterations, and a training replay's rows carry its iteration too. ``episode/start`` holds one
text row per episode at its reset state ("episode 3", "iteration 20").

Episodes are buffered and sent with one ``send_columns`` call per entity: a ``log`` call per step
would cost about 200 times more.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import shutil
import socket
import sys
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Optional, Protocol, Sequence

import gymnasium
import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID = "safe_suite"
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_REPLAY_EVERY = 10
"""Training iterations between two episode replays (``TrainingRecorder``)."""
DEFAULT_FLUSH_EVERY_STEPS = 20_000
"""Steps an ``EpisodeRecorder`` buffers before sending (amortises the per-entity send cost)."""

ZONE_PREFIX = "zone"
ZONE_RGBA = (230, 30, 30, 120)  # translucent red
LIMIT_RGBA = (230, 30, 30, 255)
SITE_MIN_RADIUS = 0.01  # m

_ENTITY_NAME = re.compile(r"[^A-Za-z0-9_\-]")


class RecordingModeError(ValueError):
    """A ``--rerun`` / ``--out`` target that cannot be used; the one-line message says what to do."""


# --- where the recording goes ---------------------------------------------------------------------


@dataclass(frozen=True)
class RecordingMode:
    """A parsed ``save:PATH.rrd | spawn | connect[:URL]``."""

    kind: str
    """'save', 'spawn' or 'connect'."""
    target: str = ""
    """The .rrd path for 'save', the gRPC URL for 'connect', empty for 'spawn'."""


def parse_recording_mode(mode: str) -> RecordingMode:
    """Parse ``save:PATH.rrd``, ``spawn`` or ``connect[:URL]``; RecordingModeError otherwise."""
    kind, _, target = mode.partition(":")
    expected = "expected save:PATH.rrd, spawn or connect[:URL]"
    if kind == "save":
        if not target:
            raise RecordingModeError(f"rerun mode {mode!r} names no file; {expected}")
        if Path(target).suffix != ".rrd":
            raise RecordingModeError(f"rerun output {target!r} must end in .rrd (the file the rerun viewer opens)")
        return RecordingMode("save", target)
    if kind == "spawn":
        if target:
            raise RecordingModeError(f"rerun mode {mode!r}: spawn takes no argument; {expected}")
        return RecordingMode("spawn")
    if kind == "connect":
        return RecordingMode("connect", target or DEFAULT_CONNECT_URL)
    raise RecordingModeError(f"unknown rerun mode {mode!r}; {expected}")


def check_recording_mode(mode: str | RecordingMode) -> RecordingMode:
    """Everything that can fail about ``mode`` checked up front (before any training or episode).

    - ``save``: the parent folder is created if missing and the file must be writable;
    - ``spawn``: the rerun viewer executable and a display must be available;
    - ``connect``: a viewer must be listening at the URL.
    Raises RecordingModeError with one line saying what to do instead.
    """
    parsed = parse_recording_mode(mode) if isinstance(mode, str) else mode
    if parsed.kind == "save":
        _check_writable(Path(parsed.target).expanduser())
    elif parsed.kind == "spawn":
        _viewer_executable()
    else:
        _check_listening(parsed.target)
    return parsed


def open_recording(
    mode: str,
    *,
    blueprint: Optional[rrb.Blueprint] = None,
    recording_name: Optional[str] = None,
    application_id: str = APPLICATION_ID,
) -> rr.RecordingStream:
    """A recording stream writing to ``save:PATH.rrd``, a spawned viewer, or ``connect[:URL]``.

    ``blueprint`` becomes the recording's default layout (see :func:`default_blueprint`).
    Raises RecordingModeError (one line) before anything is written when the target is unusable.
    """
    parsed = check_recording_mode(mode)
    stream = rr.RecordingStream(application_id)
    if recording_name:
        stream.send_recording_name(recording_name)
    try:
        if parsed.kind == "save":
            stream.save(Path(parsed.target).expanduser(), default_blueprint=blueprint)
        elif parsed.kind == "spawn":
            # rerun looks for its viewer on PATH; a venv's bin folder is not on it unless activated.
            folder = str(Path(_viewer_executable()).parent)
            if folder not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = folder + os.pathsep + os.environ.get("PATH", "")
            stream.spawn(default_blueprint=blueprint)
        else:
            stream.connect_grpc(parsed.target, default_blueprint=blueprint)
    except RecordingModeError:
        raise
    except Exception as error:  # rerun reports sink failures as RuntimeError / ValueError
        hint = "" if parsed.kind == "save" else "; record to a file with save:PATH.rrd instead"
        reason = " ".join(str(error).split())  # one line
        raise RecordingModeError(f"cannot open rerun {parsed.kind} {parsed.target}: {reason}{hint}") from None
    return stream


def _check_writable(path: Path) -> None:
    if path.is_dir():
        raise RecordingModeError(f"rerun output {path} is a folder; give a file name ending in .rrd")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        existed = path.exists()
        with open(path, "ab"):
            pass
        if not existed:
            path.unlink()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise RecordingModeError(f"cannot write the rerun recording {path}: {reason}; choose a writable path") from None


def _viewer_executable() -> str:
    """The rerun viewer to spawn, checked to be able to open a window; RecordingModeError if not."""
    use_save = "record to a file with --rerun save:PATH.rrd and open it with `rerun PATH.rrd` where there is a screen"
    candidates = [shutil.which("rerun"), str(Path(sys.executable).with_name("rerun"))]
    executable = next((c for c in candidates if c and os.access(c, os.X_OK)), None)
    if executable is None:
        raise RecordingModeError(f"spawn needs the rerun viewer executable, which was not found on PATH; {use_save}")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RecordingModeError(f"spawn needs a display for the rerun viewer, but DISPLAY and WAYLAND_DISPLAY "
                                 f"are unset (headless machine); {use_save}")
    return executable


def _check_listening(url: str) -> None:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise RecordingModeError(f"rerun URL {url!r} is not of the form rerun+http://HOST:PORT/proxy")
    port = parts.port or (443 if parts.scheme == "rerun+https" else 9876)
    try:
        socket.create_connection((parts.hostname, port), timeout=1.0).close()
    except OSError:
        raise RecordingModeError(f"no rerun viewer is listening at {url}; start one with `rerun` first, "
                                 f"or record to a file with save:PATH.rrd") from None


# --- the scene: MJCF model -> rerun primitives ------------------------------------------------------


def _entity_name(name: str, fallback: str) -> str:
    return _ENTITY_NAME.sub("_", name) if name else fallback


def _rgba8(rgba: np.ndarray) -> tuple[int, int, int, int]:
    return tuple(int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgba)  # type: ignore[return-value]


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) quaternions to rerun's (x, y, z, w); works on (..., 4)."""
    return np.concatenate([wxyz[..., 1:], wxyz[..., :1]], axis=-1)


def _rotate(wxyz: np.ndarray, vector: np.ndarray) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, wxyz)
    return matrix.reshape(3, 3) @ vector


def primitive_for(model: mujoco.MjModel, geom_type: int, size: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                  rgba: tuple[int, int, int, int], mesh_id: int = -1) -> Optional[Any]:
    """The rerun archetype drawing one MuJoCo shape of ``geom_type`` (an ``mjtGeom``) placed at
    ``pos`` / ``quat`` (w, x, y, z) in its body's frame; None for planes (the floor) and for
    shapes rerun cannot draw (height fields, SDFs)."""
    geom = mujoco.mjtGeom
    quaternion = [_xyzw(np.asarray(quat, dtype=np.float64))]
    if geom_type == geom.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=quaternion, colors=[rgba],
                          fill_mode="solid")
    if geom_type == geom.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], quaternions=quaternion, colors=[rgba],
                               fill_mode="solid")
    if geom_type == geom.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], centers=[pos], quaternions=quaternion, colors=[rgba],
                               fill_mode="solid")
    if geom_type == geom.mjGEOM_CAPSULE:
        # MuJoCo: centred at pos along the local z axis, radius size[0], half-length size[1].
        # rerun: from the translation along +z for ``length`` (the centres of the end caps).
        start = np.asarray(pos) - _rotate(quat, np.array([0.0, 0.0, size[1]]))
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start], quaternions=quaternion,
                             colors=[rgba])
    if geom_type == geom.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos], quaternions=quaternion,
                              colors=[rgba], fill_mode="solid")
    if geom_type == geom.mjGEOM_PLANE:
        # Not drawn: a plane is the floor, often far larger than the task (12 x 8 m under a 5 m
        # rail), and the 3D view draws its own ground grid.
        return None
    if geom_type == geom.mjGEOM_MESH and mesh_id >= 0:
        start, count = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        face_start, face_count = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        matrix = np.empty(9)
        mujoco.mju_quat2Mat(matrix, quat)
        vertices = model.mesh_vert[start:start + count] @ matrix.reshape(3, 3).T + pos
        return rr.Mesh3D(vertex_positions=vertices, triangle_indices=model.mesh_face[face_start:face_start + face_count],
                         albedo_factor=rgba)
    return None  # mjGEOM_HFIELD, mjGEOM_SDF: not drawn either


@dataclass(frozen=True)
class SceneItem:
    """One static shape of the scene."""

    entity_path: str
    archetype: Any
    kind: str
    """'zone', 'geom' or 'site'."""


class MujocoScene:
    """A compiled MJCF model as rerun entities: static shapes once, body poses per state."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._data = mujoco.MjData(model)
        self.body_paths: list[str] = ["world"]
        used: set[str] = {"world"}
        for body in range(1, model.nbody):
            name = _entity_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or "", f"body_{body}")
            path = f"world/bodies/{name}"
            if path in used:
                path = f"{path}_{body}"
            used.add(path)
            self.body_paths.append(path)
        self.items: list[SceneItem] = self._geoms() + self._sites()

    def _geoms(self) -> list[SceneItem]:
        model = self.model
        items = []
        for geom in range(model.ngeom):
            raw_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
            name = _entity_name(raw_name, f"geom_{geom}")
            body = int(model.geom_bodyid[geom])
            material = int(model.geom_matid[geom])
            rgba = _rgba8(model.mat_rgba[material] if material >= 0 else model.geom_rgba[geom])
            is_zone = body == 0 and raw_name.startswith(ZONE_PREFIX)
            if is_zone:
                rgba = ZONE_RGBA
            archetype = primitive_for(model, int(model.geom_type[geom]), model.geom_size[geom], model.geom_pos[geom],
                                      model.geom_quat[geom], rgba, int(model.geom_dataid[geom]))
            if archetype is None:
                continue
            if is_zone:
                path, kind = f"world/zones/{name}", "zone"
            elif body == 0:
                path, kind = f"world/geoms/{name}", "geom"
            else:
                path, kind = f"{self.body_paths[body]}/geoms/{name}", "geom"
            items.append(SceneItem(path, archetype, kind))
        return items

    def _sites(self) -> list[SceneItem]:
        model = self.model
        items = []
        for site in range(model.nsite):
            name = _entity_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, site) or "", f"site_{site}")
            body = int(model.site_bodyid[site])
            size = np.maximum(model.site_size[site], SITE_MIN_RADIUS)
            archetype = primitive_for(model, int(model.site_type[site]), size, model.site_pos[site],
                                      model.site_quat[site], _rgba8(model.site_rgba[site]))
            if archetype is None:
                continue
            parent = "world" if body == 0 else self.body_paths[body]
            items.append(SceneItem(f"{parent}/sites/{name}", archetype, "site"))
        return items

    def log_static(self, stream: rr.RecordingStream) -> None:
        """Log the z-up world and every geom and site, once (static: valid at every time)."""
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for item in self.items:
            stream.log(item.entity_path, item.archetype, static=True)

    def body_poses(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions (S, nbody, 3) and quaternions (S, nbody, 4; rerun's x, y, z, w) of every
        body in each of the S states ``qpos`` (S, nq).

        The forward kinematics of ``mj_kinematics``, vectorised over the states with numpy: a few
        array operations per body instead of one MuJoCo call per state (which would cost as much
        as the env step being recorded). Models with mocap bodies use ``mj_kinematics`` itself.
        """
        states = np.asarray(qpos, dtype=np.float64).reshape(-1, self.model.nq)
        if self.model.nmocap:
            positions, quaternions = self.body_poses_by_mj_kinematics(states)
        else:
            positions, quaternions = _vectorised_kinematics(self.model, states)
        return positions, _xyzw(quaternions)

    def body_poses_by_mj_kinematics(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (S, nbody, 3) and MuJoCo (w, x, y, z) quaternions by ``mj_kinematics``, state by state."""
        model, data = self.model, self._data
        positions = np.empty((len(states), model.nbody, 3))
        quaternions = np.empty((len(states), model.nbody, 4))
        for index, state in enumerate(states):
            data.qpos[:] = state
            mujoco.mj_kinematics(model, data)
            positions[index] = data.xpos
            quaternions[index] = data.xquat
        return positions, quaternions


def _quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (w, x, y, z) quaternions, broadcast over leading axes."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products over the last axis (np.cross's own overhead dominates for small batches)."""
    ax, ay, az = np.moveaxis(a, -1, 0)
    bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _rotate_by(quaternion: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """``vector`` (..., 3) rotated by unit (w, x, y, z) ``quaternion`` (..., 4): v + w t + u x t, t = 2 u x v."""
    axis = quaternion[..., 1:]
    twice_cross = 2.0 * _cross(axis, vector)
    return vector + quaternion[..., :1] * twice_cross + _cross(axis, twice_cross)


def _normalized(quaternion: np.ndarray) -> np.ndarray:
    return quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True)


def _vectorised_kinematics(model: mujoco.MjModel, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body poses as ``mj_kinematics`` computes them (engine_core_smooth.c), for S states at once.

    Each body starts at its parent's pose composed with its own offset (body_pos, body_quat); its
    joints then act in order: a free joint sets the pose from qpos; a slide moves along its axis by
    qpos - qpos0; a hinge (axis-angle by qpos - qpos0) or a ball (the qpos quaternion) rotates the
    body about the joint's anchor. A pose that no joint has moved yet stays one (1, ...) row, so
    fixed parts of the chain cost nothing per state.
    """
    joint = mujoco.mjtJoint
    body_positions: list[np.ndarray] = [np.zeros((1, 3))]
    body_quaternions: list[np.ndarray] = [np.array([[1.0, 0.0, 0.0, 0.0]])]
    for body in range(1, model.nbody):
        parent = model.body_parentid[body]
        first_joint, joint_count = model.body_jntadr[body], model.body_jntnum[body]
        if joint_count == 1 and model.jnt_type[first_joint] == joint.mjJNT_FREE:
            address = model.jnt_qposadr[first_joint]
            body_positions.append(states[:, address:address + 3])
            body_quaternions.append(_normalized(states[:, address + 3:address + 7]))
            continue
        position = body_positions[parent] + _rotate_by(body_quaternions[parent], model.body_pos[body])
        quaternion = _quaternion_product(body_quaternions[parent], model.body_quat[body])
        for joint_id in range(first_joint, first_joint + max(joint_count, 0)):
            kind, address = model.jnt_type[joint_id], model.jnt_qposadr[joint_id]
            if kind == joint.mjJNT_SLIDE:
                axis = _rotate_by(quaternion, model.jnt_axis[joint_id])
                position = position + axis * (states[:, address] - model.qpos0[address])[:, None]
                continue
            anchor = position + _rotate_by(quaternion, model.jnt_pos[joint_id])
            if kind == joint.mjJNT_HINGE:
                half_angle = 0.5 * (states[:, address] - model.qpos0[address])
                local = np.concatenate([np.cos(half_angle)[:, None],
                                        np.sin(half_angle)[:, None] * model.jnt_axis[joint_id]], axis=1)
            else:  # mjJNT_BALL (a free joint is only ever a body's single joint)
                local = _normalized(states[:, address:address + 4])
            quaternion = _quaternion_product(quaternion, local)
            position = anchor - _rotate_by(quaternion, model.jnt_pos[joint_id])  # rotate about the anchor
        body_positions.append(position)
        body_quaternions.append(_normalized(quaternion))
    count = len(states)
    positions = np.stack([np.broadcast_to(p, (count, 3)) for p in body_positions], axis=1)
    quaternions = np.stack([np.broadcast_to(q, (count, 4)) for q in body_quaternions], axis=1)
    return positions, quaternions


def qpos_from_observations(env: gymnasium.Env, observations: np.ndarray) -> np.ndarray:
    """The joint positions (S, nq) behind raw observations (S, obs_dim) of one of the suite's tasks.

    Training traces carry observations, not MuJoCo states; a replay needs qpos only (poses follow
    by kinematics). CartPole observes [x, x_dot, theta, theta_dot]; Acrobot observes
    [cos t1, sin t1, cos t2, sin t2, t1_dot, t2_dot]. A new task adds its line here.
    """
    from safe_suite.envs.acrobot import SafeAcrobotEnv
    from safe_suite.envs.cartpole import SafeCartPoleEnv

    task = env.unwrapped
    observations = np.asarray(observations, dtype=np.float64)
    if isinstance(task, SafeCartPoleEnv):
        return observations[:, [0, 2]]
    if isinstance(task, SafeAcrobotEnv):
        return np.arctan2(observations[:, [1, 3]], observations[:, [0, 2]])
    raise TypeError(f"no observation -> qpos mapping for {type(task).__name__}; add one to qpos_from_observations")


# --- episodes ---------------------------------------------------------------------------------------


class RecordedEpisode(NamedTuple):
    """What an episode added up to (undiscounted)."""

    length: int
    episode_return: float
    episode_costs: np.ndarray
    """Episode cost per constraint, in ``cost_names`` order."""
    terminated: bool


class EpisodeRecorder:
    """Buffers episodes (states, actions, rewards, costs) and sends them as columns.

    Call :meth:`start_episode` with the reset state, :meth:`record_step` after every env step,
    :meth:`end_episode` at the end, and :meth:`close` when done. The buffer is sent when it holds
    ``flush_every_steps`` steps at the end of an episode (so that short episodes share the fixed
    cost of a send), on :meth:`flush`, and on :meth:`close`. Recording a step costs a few list
    appends; poses, running totals and columns are computed per send, vectorised. (Sending from a
    background thread was measured slower: the sender and the stepping thread contend for the GIL.)
    """

    def __init__(self, stream: rr.RecordingStream, scene: MujocoScene, cost_names: Sequence[str],
                 cost_limits: Sequence[float], control_timestep: float, *, episode_timeline: Optional[str] = None,
                 flush_every_steps: int = DEFAULT_FLUSH_EVERY_STEPS, log_scene: bool = True) -> None:
        self.stream = stream
        self.scene = scene
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        if self.cost_limits.shape != (len(self.cost_names),):
            raise ValueError(f"{len(self.cost_names)} cost limits expected ({', '.join(self.cost_names)}), "
                             f"got {self.cost_limits.shape}")
        self.control_timestep = float(control_timestep)
        self.episode_timeline = episode_timeline
        self.flush_every_steps = int(flush_every_steps)
        self._cost_paths = [_entity_name(name, f"cost_{i}") for i, name in enumerate(self.cost_names)]
        self._nq = scene.model.nq
        self._next_step = 0  # the step (tick) of the next state sent
        # The episode open at the last send continues into the next one from these totals.
        self._open_number = 0
        self._open_length = 0
        self._open_return = 0.0
        self._open_costs = np.zeros(len(self.cost_names))
        self._clear()
        if log_scene:
            scene.log_static(stream)
        self._log_styles()

    def _clear(self) -> None:
        # Flat lists of floats: appending is cheapest per step, and they convert to arrays fastest.
        self._state_values: list[float] = []  # qpos of every state, reset states included
        self._starts: list[tuple[int, int, int]] = []  # (state index, step index, number) per episode begun
        self._actions: list[Any] = []
        self._rewards: list[float] = []
        self._cost_values: list[float] = []

    def _log_styles(self) -> None:
        log = self.stream.log
        log("episode/reward", rr.SeriesLines(names="reward"), static=True)
        log("episode/return", rr.SeriesLines(names="return (running)"), static=True)
        for name, path in zip(self.cost_names, self._cost_paths):
            log(f"episode/cost/{path}", rr.SeriesPoints(names=f"{name} cost", marker_sizes=2.0), static=True)
            log(f"episode/cost_total/{path}", rr.SeriesLines(names=f"{name} episode cost", widths=2.0), static=True)
            log(f"episode/cost_limit/{path}", rr.SeriesLines(names=f"{name} limit", colors=LIMIT_RGBA), static=True)

    @property
    def buffered_steps(self) -> int:
        return len(self._rewards)

    def start_episode(self, qpos: np.ndarray, number: int) -> None:
        """A new episode from the reset state ``qpos`` (nq,); ``number`` goes on the episode timeline."""
        self._starts.append((len(self._state_values) // self._nq, len(self._rewards), int(number)))
        self._state_values.extend(np.asarray(qpos, dtype=np.float64).reshape(self._nq).tolist())

    def record_step(self, qpos: np.ndarray, action: Any, reward: float, costs: np.ndarray) -> None:
        """One env step: the state after it (``qpos``, an array, copied), the action, its reward and
        ``info["costs"]`` (an array, copied)."""
        self._state_values.extend(qpos.tolist())
        self._actions.append(action)
        self._rewards.append(reward)
        self._cost_values.extend(costs.tolist())

    def end_episode(self, terminated: bool = False) -> RecordedEpisode:
        """Close the episode and return its totals; sends the buffer once it holds
        ``flush_every_steps`` steps."""
        if self._starts:
            first = self._starts[-1][1]
            length, episode_return, episode_costs = 0, 0.0, [0.0] * len(self.cost_names)
        else:  # begun before the last send
            first = 0
            length, episode_return, episode_costs = self._open_length, self._open_return, self._open_costs.tolist()
        length += len(self._rewards) - first
        episode_return += sum(self._rewards[first:])
        # Plain Python sums: for a short episode numpy's call overhead would cost more than the sums.
        num_costs = len(self.cost_names)
        episode_costs = np.array([total + sum(self._cost_values[first * num_costs + i::num_costs])
                                  for i, total in enumerate(episode_costs)], dtype=np.float64)
        if self.buffered_steps >= self.flush_every_steps:
            self.flush()
        return RecordedEpisode(length, episode_return, episode_costs, bool(terminated))

    def record_episode(self, qpos: np.ndarray, actions: np.ndarray, rewards: np.ndarray, costs: np.ndarray,
                       number: int) -> None:
        """A whole episode at once, then sent: states (L + 1, nq) from the reset state on, actions
        (L, ...), rewards (L,), costs (L, p)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        length = len(rewards)
        if qpos.shape[0] != length + 1 or len(actions) != length or len(costs) != length:
            raise ValueError(f"an episode of {length} steps needs {length + 1} states and {length} actions and "
                             f"costs; got {qpos.shape[0]}, {len(actions)}, {len(costs)}")
        self.start_episode(qpos[0], number)
        self._state_values.extend(qpos[1:].reshape(-1).tolist())
        self._actions.extend(np.asarray(actions))
        self._rewards.extend(np.asarray(rewards, dtype=np.float64).tolist())
        self._cost_values.extend(np.asarray(costs, dtype=np.float64).reshape(-1).tolist())
        self.flush()

    def flush(self) -> None:
        """Send everything buffered: one ``send_columns`` per body and per series."""
        if not self._state_values:
            return
        num_costs = len(self.cost_names)
        states = np.asarray(self._state_values, dtype=np.float64).reshape(-1, self._nq)
        steps = self._next_step + np.arange(len(states), dtype=np.int64)
        self._next_step += len(states)
        start_states = np.array([start[0] for start in self._starts], dtype=np.int64)
        start_numbers = np.array([start[2] for start in self._starts], dtype=np.int64)
        # Episode number of every state: the open episode's up to the first start, then each start's.
        segment_lengths = np.diff(np.concatenate([[0], start_states, [len(states)]]))
        numbers = np.repeat(np.concatenate([[self._open_number], start_numbers]), segment_lengths)
        is_reset = np.zeros(len(states), dtype=bool)
        is_reset[start_states] = True

        state_indexes = self._indexes(steps, numbers)
        positions, quaternions = self.scene.body_poses(states)
        for body in range(1, self.scene.model.nbody):
            self.stream.send_columns(
                self.scene.body_paths[body], indexes=state_indexes,
                columns=rr.Transform3D.columns(translation=positions[:, body], quaternion=quaternions[:, body]))
        if self._starts:  # one text row per episode, at its reset state
            label = self.episode_timeline or "episode"
            self.stream.send_columns(
                "episode/start", indexes=self._indexes(steps[start_states], start_numbers),
                columns=rr.TextLog.columns(text=[f"{label} {number}" for number in start_numbers.tolist()]))

        num_steps = len(self._rewards)
        if num_steps:
            after_step = ~is_reset
            step_indexes = self._indexes(steps[after_step], numbers[after_step])
            starts_episode = np.zeros(num_steps, dtype=bool)
            starts_episode[[start[1] for start in self._starts if start[1] < num_steps]] = True
            rewards = np.asarray(self._rewards, dtype=np.float64)
            costs = np.asarray(self._cost_values, dtype=np.float64).reshape(num_steps, num_costs)
            returns = _running_sums(rewards[:, None], starts_episode, np.array([self._open_return]))[:, 0]
            totals = _running_sums(costs, starts_episode, self._open_costs)
            actions = _action_rows(self._actions)
            send = self.stream.send_columns
            send("episode/action", indexes=step_indexes, columns=rr.Scalars.columns(scalars=actions))
            send("episode/reward", indexes=step_indexes, columns=rr.Scalars.columns(scalars=rewards))
            send("episode/return", indexes=step_indexes, columns=rr.Scalars.columns(scalars=returns))
            # A limit is a constant line: its value at each episode's first and last step draws it.
            ends_episode = np.roll(starts_episode, -1)
            ends_episode[-1] = True
            limit_rows = starts_episode | ends_episode
            limit_rows[0] = True
            limit_indexes = self._indexes(steps[after_step][limit_rows], numbers[after_step][limit_rows])
            for i, path in enumerate(self._cost_paths):
                send(f"episode/cost/{path}", indexes=step_indexes, columns=rr.Scalars.columns(scalars=costs[:, i]))
                send(f"episode/cost_total/{path}", indexes=step_indexes,
                     columns=rr.Scalars.columns(scalars=totals[:, i]))
                send(f"episode/cost_limit/{path}", indexes=limit_indexes,
                     columns=rr.Scalars.columns(scalars=np.full(int(limit_rows.sum()), self.cost_limits[i])))
            self._open_return, self._open_costs = float(returns[-1]), totals[-1].copy()
        if self._starts:
            last_start_step = self._starts[-1][1]
            self._open_number = self._starts[-1][2]
            self._open_length = num_steps - last_start_step
            if last_start_step == num_steps:  # the last episode has taken no step yet
                self._open_return, self._open_costs = 0.0, np.zeros(num_costs)
        else:
            self._open_length += num_steps
        self._clear()

    def _indexes(self, steps: np.ndarray, episode_numbers: np.ndarray) -> list[rr.TimeColumn]:
        # Whole nanoseconds, rounded: steps * 0.02 s in floating point would give 4.099999999 s.
        sim_time = np.rint(steps * (self.control_timestep * 1e9)).astype(np.int64).astype("timedelta64[ns]")
        indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=sim_time)]
        if self.episode_timeline is not None:
            indexes.append(rr.TimeColumn(self.episode_timeline, sequence=episode_numbers))
        return indexes

    def close(self) -> None:
        """Send what is buffered, wait until it is written, and end the stream (a saved file gets
        its footer)."""
        self.flush()
        self.stream.flush()
        self.stream.disconnect()


def _action_rows(actions: list[Any]) -> np.ndarray:
    """Actions (T, action_dim) as float64: ints for Discrete, arrays for Box."""
    if isinstance(actions[0], np.ndarray) and actions[0].ndim:
        return np.concatenate(actions).astype(np.float64).reshape(len(actions), -1)
    return np.fromiter(actions, dtype=np.float64, count=len(actions)).reshape(-1, 1)


def _running_sums(values: np.ndarray, starts: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """Cumulative sums of ``values`` (T, k) that restart where ``starts`` (T,) is True; rows before
    the first restart continue from ``carry`` (k,)."""
    sums = np.cumsum(values, axis=0)
    rows = np.arange(len(values))
    last_restart = np.maximum.accumulate(np.where(starts, rows, -1))  # -1: no restart yet
    before_segment = np.zeros_like(sums)
    later = last_restart > 0
    before_segment[later] = sums[last_restart[later] - 1]
    result = sums - before_segment
    result[last_restart < 0] += carry
    return result


def env_recorder(stream: rr.RecordingStream, env: gymnasium.Env, *, episode_timeline: Optional[str] = None,
                 flush_every_steps: int = DEFAULT_FLUSH_EVERY_STEPS) -> EpisodeRecorder:
    """An :class:`EpisodeRecorder` for one of the suite's envs (its model, costs, limits, timestep)."""
    task = env.unwrapped
    return EpisodeRecorder(stream, MujocoScene(task.model), task.cost_names, task.cost_limits,
                           float(task.model.opt.timestep), episode_timeline=episode_timeline,
                           flush_every_steps=flush_every_steps)


def record_episodes(env: gymnasium.Env, recorder: EpisodeRecorder, episodes: int, seed: int,
                    choose_action: Optional[Callable[[np.ndarray], Any]] = None) -> list[RecordedEpisode]:
    """Run and record ``episodes`` episodes; episode e resets with seed ``seed + e``.

    ``choose_action(observation)`` is the policy; without one, actions are drawn uniformly from the
    action space (seeded with ``seed``). Returns each episode's length, return and costs.
    """
    if choose_action is None:
        env.action_space.seed(seed)
        sample = env.action_space.sample
        choose_action = lambda observation: sample()  # noqa: E731
    qpos = env.unwrapped.data.qpos
    record_step, step = recorder.record_step, env.step
    summaries = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        recorder.start_episode(qpos, episode)
        terminated = truncated = False
        while not (terminated or truncated):
            action = choose_action(observation)
            observation, reward, terminated, truncated, info = step(action)
            record_step(qpos, action, reward, info["costs"])
        summaries.append(recorder.end_episode(terminated))
    return summaries


# --- training -----------------------------------------------------------------------------------------


class EpisodeTraceLike(Protocol):
    """One finished episode as the training loop hands it over (``algos.rollout.EpisodeTrace``)."""

    observations: np.ndarray  # (L + 1, obs_dim) raw, s_0 .. s_L
    actions: np.ndarray  # (L, ...)
    rewards: np.ndarray  # (L,)
    costs: np.ndarray  # (L, p)


class TrainingRecorder:
    """Streams training to rerun; fits ``algos.train.Recorder`` (wants_episode / on_episode / on_iteration).

    Per iteration (the ``iteration`` timeline): the return, each cost with its limit, CRPO's step
    target, PDO's multipliers, the mean episode length. Every ``replay_every`` iterations, one
    episode of the iteration's batch as a 3D replay with its costs (the ``step`` timeline, each
    replay after the previous one, its rows also at its iteration).
    """

    def __init__(self, stream: rr.RecordingStream, env_id: str, cost_limits: Optional[Sequence[float]] = None,
                 replay_every: int = DEFAULT_REPLAY_EVERY) -> None:
        if replay_every < 0:
            raise ValueError(f"replay_every must be >= 0 (0 = no replays), got {replay_every}")
        import safe_suite  # noqa: F401  (registers the ids)

        kwargs = {} if cost_limits is None else {"cost_limits": tuple(float(d) for d in cost_limits)}
        self.env = gymnasium.make(env_id, **kwargs)
        task = self.env.unwrapped
        self.stream = stream
        self.replay_every = int(replay_every)
        self.cost_names: tuple[str, ...] = tuple(task.cost_names)
        self.cost_limits = np.asarray(task.cost_limits, dtype=np.float64)
        self._cost_paths = [_entity_name(name, f"cost_{i}") for i, name in enumerate(self.cost_names)]
        self.episodes = env_recorder(stream, self.env, episode_timeline="iteration")
        log = stream.log
        log("training/return", rr.SeriesLines(names="return", widths=2.0), static=True)
        for name, path in zip(self.cost_names, self._cost_paths):
            log(f"training/cost/{path}", rr.SeriesLines(names=f"{name} cost", widths=2.0), static=True)
            log(f"training/cost_limit/{path}", rr.SeriesLines(names=f"{name} limit", colors=LIMIT_RGBA), static=True)

    def wants_episode(self, iteration: int) -> bool:
        """Replay iterations 1, 1 + K, 1 + 2K, ... (K = ``replay_every``; none when K = 0)."""
        return self.replay_every > 0 and (iteration - 1) % self.replay_every == 0

    def on_episode(self, iteration: int, episode: EpisodeTraceLike) -> None:
        """Record one finished episode of iteration ``iteration`` as a replay."""
        qpos = qpos_from_observations(self.env, episode.observations)
        self.episodes.record_episode(qpos, episode.actions, episode.rewards, episode.costs, number=iteration)

    def on_iteration(self, iteration: int, metrics: Mapping[str, float | str]) -> None:
        """Log one ``metrics.csv`` row (``return``, ``cost_<name>``, ``crpo_target``, ``lambda_<name>``, ...)."""
        stream = self.stream
        stream.set_time("iteration", sequence=int(iteration))
        if "env_steps" in metrics:
            stream.set_time("env_steps", sequence=int(metrics["env_steps"]))

        def scalar(path: str, key: str) -> None:
            value = metrics.get(key)
            if isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value)):
                stream.log(path, rr.Scalars(float(value)))

        scalar("training/return", "return")
        scalar("training/episode_length", "episode_length")
        for name, path, limit in zip(self.cost_names, self._cost_paths, self.cost_limits):
            scalar(f"training/cost/{path}", f"cost_{name}")
            stream.log(f"training/cost_limit/{path}", rr.Scalars(float(limit)))
            scalar(f"training/lambda/{path}", f"lambda_{name}")
        target = metrics.get("crpo_target")
        if isinstance(target, str) and target:
            stream.log("training/crpo_target", rr.StateChange(state=target))
        stream.reset_time()

    def close(self) -> None:
        """Send what is buffered, wait until it is written and end the stream; closes the helper env."""
        self.episodes.close()
        self.env.close()


# --- layout -------------------------------------------------------------------------------------------


def default_eye(model: mujoco.MjModel) -> rrb.EyeControls3D:
    """The 3D view's starting eye: the model's first fixed camera (in the worldbody) if it has one,
    as MuJoCo's renderer shows it, else a view from -y onto the model's centre."""
    center = np.asarray(model.stat.center, dtype=np.float64)
    world_cameras = np.flatnonzero(model.cam_bodyid == 0) if model.ncam else []
    if len(world_cameras):
        camera = int(world_cameras[0])
        position = np.array(model.cam_pos[camera])
        forward = _rotate(model.cam_quat[camera], np.array([0.0, 0.0, -1.0]))  # a MuJoCo camera looks along -z
        up = _rotate(model.cam_quat[camera], np.array([0.0, 1.0, 0.0]))
        target = position + forward * float(np.linalg.norm(center - position))
    else:
        extent = float(model.stat.extent)
        position, target, up = center + np.array([0.0, -2.0 * extent, 0.5 * extent]), center, np.array([0, 0, 1.0])
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position, look_target=target, eye_up=up)


def default_blueprint(cost_names: Sequence[str], model: Optional[mujoco.MjModel] = None,
                      training: bool = False) -> rrb.Blueprint:
    """The 3D scene beside time series: each cost's episode total against its limit, and the return.

    ``model`` sets the starting eye (:func:`default_eye`). With ``training``, a "training" tab
    comes first: return, each cost against its limit, CRPO's target and PDO's multipliers per
    iteration; the episode tab then shows the replays.
    """
    paths = [_entity_name(name, f"cost_{i}") for i, name in enumerate(cost_names)]
    episode_views = [
        rrb.TimeSeriesView(name=f"episode cost: {name} vs limit",
                           contents=[f"episode/cost_total/{path}", f"episode/cost_limit/{path}",
                                     f"episode/cost/{path}"])
        for name, path in zip(cost_names, paths)
    ]
    episode_views.append(rrb.TimeSeriesView(name="episode return and reward",
                                            contents=["episode/return", "episode/reward"]))
    episode_panel = rrb.Vertical(*episode_views, name="episode")
    scene = rrb.Spatial3DView(origin="world", name="scene",
                              eye_controls=default_eye(model) if model is not None else None)
    if not training:
        return rrb.Blueprint(rrb.Horizontal(scene, episode_panel, column_shares=[3, 2]),
                             rrb.TimePanel(timeline="step"), collapse_panels=True)
    training_views = [rrb.TimeSeriesView(name="training return", contents=["training/return"])]
    training_views += [
        rrb.TimeSeriesView(name=f"training cost: {name} vs limit",
                           contents=[f"training/cost/{path}", f"training/cost_limit/{path}"])
        for name, path in zip(cost_names, paths)
    ]
    training_views.append(rrb.TimeSeriesView(name="PDO multipliers", contents=["training/lambda/**"]))
    training_views.append(rrb.StateTimelineView(name="CRPO target", contents=["training/crpo_target"]))
    training_panel = rrb.Vertical(*training_views, name="training")
    return rrb.Blueprint(rrb.Horizontal(scene, rrb.Tabs(training_panel, episode_panel), column_shares=[1, 1]),
                         rrb.TimePanel(timeline="iteration"), collapse_panels=True)


def open_training_recording(mode: str, env_id: str, cost_limits: Optional[Sequence[float]] = None,
                            replay_every: int = DEFAULT_REPLAY_EVERY,
                            recording_name: Optional[str] = None) -> TrainingRecorder:
    """The recorder ``safe-suite train --rerun MODE`` hands to the training loop.

    Checks ``mode`` first (RecordingModeError, one line, before any training), opens the stream
    with the training blueprint and returns a :class:`TrainingRecorder`; call its ``close()``
    when training ends.
    """
    import safe_suite  # noqa: F401  (registers the ids)

    check_recording_mode(mode)
    try:
        task = gymnasium.make(env_id).unwrapped
    except gymnasium.error.Error as error:
        raise ValueError(f"unknown env {env_id!r}: {error}") from None
    stream = open_recording(mode, blueprint=default_blueprint(task.cost_names, task.model, training=True),
                            recording_name=recording_name)
    return TrainingRecorder(stream, env_id, cost_limits, replay_every)
