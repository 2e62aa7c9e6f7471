"""Rerun recordings of the suite's MuJoCo tasks: the MJCF scene, episodes and training curves.

Layer 1: this module knows the envs and rerun-sdk, never torch or ``algos``. The training loop
(``algos.train``) takes an optional recorder object; :class:`TrainingRecorder` is one.

The scene is built from the compiled ``MjModel`` alone, so a new model needs no drawing code:
every geom becomes the rerun primitive of its type (box, capsule, cylinder, sphere / ellipsoid,
mesh) in its body's frame, every site a small shape of its type, and each moving body gets one
pose (``Transform3D``) per state. In a model with a floating base (the locomotion robots) planes
are drawn, each as a thin slab whose top face is the plane, and the viewer's grid lies on the
floor; in a fixed mechanism (CartPole, Acrobot) they are left to the viewer's ground grid
(:func:`draws_planes`). World geoms whose name starts with ``zone`` are the forbidden zones and are
drawn as translucent red boxes.

Entity paths (``<name>`` is the MJCF name, ``geom_<id>`` when unnamed)::

    world                                   z-up view coordinates
    world/zones/<geom>                      forbidden zones (static)
    world/geoms/<geom>, world/sites/<site>  the other world geoms and sites: rail, goal line, floor (static)
    world/bodies/<body>                     the body's pose in the world, one row per state
    world/bodies/<body>/geoms/<geom>        its geoms, in the body frame (static)
    world/bodies/<body>/sites/<site>        its sites (e.g. pole_tip, tip)
    episode/start                           "episode <n>" at each episode's reset state
    episode/action                          the action of each step (one series per action dimension)
    episode/reward                          two series per step: the reward and the running return
    episode/cost/<name>                     three series per step: the step's cost (``info["costs"]``),
                                            the running (undiscounted) episode cost and the limit d_i
    episode/velocity                        velocity tasks: two series per step, ``info["velocity"]``
                                            and the task's ``velocity_threshold``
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
would cost about 200 times more. Series drawn in one view share an entity (a row of two or three
values): rerun's cost is per row and entity, hardly per value, and it is most of a recorded step's
cost (``safe-suite perf`` measures it).
"""

from __future__ import annotations

import array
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
COST_RGBA = (150, 150, 150, 255)  # a step's cost: grey
EPISODE_COST_RGBA = (40, 110, 220, 255)  # the running episode cost: blue
VELOCITY_RGBA = (40, 110, 220, 255)  # the measured velocity: blue, against the threshold in LIMIT_RGBA
SITE_MIN_RADIUS = 0.01  # m
PLANE_THICKNESS = 0.02  # m: a drawn plane is a slab this thick below its surface
INFINITE_PLANE_HALF_SIZE = 50.0  # m: the half-extent drawn for a plane of size 0 (infinite in MuJoCo)
GRID_ABOVE_GROUND = 0.002  # m: the viewer's grid lies this far above a drawn floor, not inside its face
MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # a geom's rgba when the MJCF sets none

_SCALARS = rr.Scalars.descriptor_scalars()
_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_TEXT = rr.TextLog.descriptor_text()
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


def mujoco_rgba(model: mujoco.MjModel, material: int, rgba: np.ndarray) -> tuple[int, int, int, int]:
    """The colour MuJoCo's renderer gives a geom or site (engine_vis_visualize.c, ``setMaterial``):
    its own ``rgba`` when the MJCF set one (it differs from the default 0.5 0.5 0.5 1) or it has no
    material, else its material's. Gymnasium's robots set both a textured white material and a
    colour, and are drawn in the colour."""
    if material >= 0 and tuple(float(c) for c in rgba) == MUJOCO_DEFAULT_RGBA:
        return _rgba8(model.mat_rgba[material])
    return _rgba8(rgba)


def draws_planes(model: mujoco.MjModel) -> bool:
    """Whether the scene draws the model's planes: when it has a floating base, a root body that
    translates in more than one direction (a free joint, or two or more slide joints: Gymnasium's
    planar robots slide in x and z, the Swimmer in x and y). Such a robot travels over its floor,
    so the floor is drawn; a fixed mechanism (CartPole's cart on its rail, the Acrobot) keeps the
    viewer's grid."""
    free, slide = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    for body in range(1, model.nbody):
        if model.body_parentid[body] != 0:
            continue
        kinds = model.jnt_type[model.body_jntadr[body]:model.body_jntadr[body] + model.body_jntnum[body]].tolist()
        if free in kinds or kinds.count(slide) >= 2:
            return True
    return False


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
    ``pos`` / ``quat`` (w, x, y, z) in its body's frame, with the compiled model's ``size``
    conventions (an MJCF ``fromto`` is already compiled into pos, quat and size); None for shapes
    rerun cannot draw (height fields, SDFs)."""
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
        # MuJoCo: the plane z = 0 of the geom frame, facing +z, half-extents size[0] x size[1]
        # (0: infinite). Drawn as a thin slab whose top face is the plane, so that what stands on
        # the plane stands on the slab.
        half_sizes = [float(half) if half > 0 else INFINITE_PLANE_HALF_SIZE for half in size[:2]]
        centre = np.asarray(pos) - _rotate(quat, np.array([0.0, 0.0, PLANE_THICKNESS / 2]))
        return rr.Boxes3D(half_sizes=[[*half_sizes, PLANE_THICKNESS / 2]], centers=[centre], quaternions=quaternion,
                          colors=[rgba], fill_mode="solid")
    if geom_type == geom.mjGEOM_MESH and mesh_id >= 0:
        start, count = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        face_start, face_count = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        matrix = np.empty(9)
        mujoco.mju_quat2Mat(matrix, quat)
        vertices = model.mesh_vert[start:start + count] @ matrix.reshape(3, 3).T + pos
        return rr.Mesh3D(vertex_positions=vertices, triangle_indices=model.mesh_face[face_start:face_start + face_count],
                         albedo_factor=rgba)
    return None  # mjGEOM_HFIELD, mjGEOM_SDF: not drawn either


def body_entity_paths(model: mujoco.MjModel) -> list[str]:
    """Each body's entity path, by body id: ``world``, then ``world/bodies/<name>``."""
    paths, used = ["world"], {"world"}
    for body in range(1, model.nbody):
        name = _entity_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or "", f"body_{body}")
        path = f"world/bodies/{name}"
        if path in used:
            path = f"{path}_{body}"
        used.add(path)
        paths.append(path)
    return paths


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
        self.body_paths: list[str] = body_entity_paths(model)
        self.items: list[SceneItem] = self._geoms() + self._sites()

    def _geoms(self) -> list[SceneItem]:
        model = self.model
        items = []
        draw_planes = draws_planes(model)
        for geom in range(model.ngeom):
            raw_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
            name = _entity_name(raw_name, f"geom_{geom}")
            body = int(model.geom_bodyid[geom])
            if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_PLANE and not draw_planes:
                continue
            is_zone = body == 0 and raw_name.startswith(ZONE_PREFIX)
            rgba = ZONE_RGBA if is_zone else mujoco_rgba(model, int(model.geom_matid[geom]), model.geom_rgba[geom])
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
                                      model.site_quat[site],
                                      mujoco_rgba(model, int(model.site_matid[site]), model.site_rgba[site]))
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
            return positions, _xyzw(quaternions)
        return _vectorised_kinematics(self.model, states)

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


_Component = Any
"""One coordinate of a pose over S states: a Python float while it is the same in every state
(world, fixed offsets, axes), else an (S,) array. Arithmetic on floats folds constants, and
products with 0 or 1 are skipped, so a fixed part of the chain or a zero axis component costs no
array operation."""


def _product(a: _Component, b: _Component) -> _Component:
    for constant, other in ((a, b), (b, a)):
        if constant.__class__ is float:
            if constant == 0.0:
                return 0.0
            if constant == 1.0:
                return other
    return a * b


def _signed_sum(*terms: tuple[float, _Component, _Component]) -> _Component:
    """The sum of sign * a * b over ``terms``, skipping zero products."""
    total: _Component = 0.0
    for sign, a, b in terms:
        product = _product(a, b)
        if product.__class__ is float and product == 0.0:
            continue
        if total.__class__ is float and total == 0.0:
            total = product if sign > 0 else -product
        else:
            total = total + product if sign > 0 else total - product
    return total


def _quaternion_product(a: Sequence[_Component], b: Sequence[_Component]) -> list[_Component]:
    """The Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [_signed_sum((1, aw, bw), (-1, ax, bx), (-1, ay, by), (-1, az, bz)),
            _signed_sum((1, aw, bx), (1, ax, bw), (1, ay, bz), (-1, az, by)),
            _signed_sum((1, aw, by), (-1, ax, bz), (1, ay, bw), (1, az, bx)),
            _signed_sum((1, aw, bz), (1, ax, by), (-1, ay, bx), (1, az, bw))]


def _cross(a: Sequence[_Component], b: Sequence[_Component]) -> list[_Component]:
    ax, ay, az = a
    bx, by, bz = b
    return [_signed_sum((1, ay, bz), (-1, az, by)), _signed_sum((1, az, bx), (-1, ax, bz)),
            _signed_sum((1, ax, by), (-1, ay, bx))]


def _rotate_by(quaternion: Sequence[_Component], vector: Sequence[_Component]) -> list[_Component]:
    """``vector`` rotated by the unit (w, x, y, z) ``quaternion``: v + w t + u x t, t = 2 u x v."""
    axis = quaternion[1:]
    twice_cross = [_product(2.0, c) for c in _cross(axis, vector)]
    return [_signed_sum((1, v, 1.0), (1, quaternion[0], t), (1, c, 1.0))
            for v, t, c in zip(vector, twice_cross, _cross(axis, twice_cross))]


def _added(a: Sequence[_Component], b: Sequence[_Component], sign: float = 1.0) -> list[_Component]:
    return [_signed_sum((1, x, 1.0), (sign, y, 1.0)) for x, y in zip(a, b)]


def _normalized(quaternion: Sequence[_Component]) -> list[_Component]:
    norm = np.sqrt(_signed_sum(*[(1, c, c) for c in quaternion]))
    return [c if c.__class__ is float and c == 0.0 else c / norm for c in quaternion]


def _vectorised_kinematics(model: mujoco.MjModel, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body poses as ``mj_kinematics`` computes them (engine_core_smooth.c), for S states at once:
    positions (S, nbody, 3) and quaternions (S, nbody, 4) in rerun's (x, y, z, w) order, laid out
    body by body (``positions[:, body]`` is contiguous, as rerun takes it).

    Each body starts at its parent's pose composed with its own offset (body_pos, body_quat); its
    joints then act in order: a free joint sets the pose from qpos; a slide moves along its axis by
    qpos - qpos0; a hinge (axis-angle by qpos - qpos0) or a ball (the qpos quaternion) rotates the
    body about the joint's anchor. Coordinates are :data:`_Component` s, so only what a joint moves
    costs array operations (CartPole's cart: one coordinate).
    """
    joint = mujoco.mjtJoint
    columns = [states[:, i] for i in range(model.nq)]
    qpos0 = model.qpos0.tolist()
    body_positions: list[list[_Component]] = [[0.0, 0.0, 0.0]]
    body_quaternions: list[list[_Component]] = [[1.0, 0.0, 0.0, 0.0]]
    for body in range(1, model.nbody):
        parent = model.body_parentid[body]
        first_joint, joint_count = model.body_jntadr[body], model.body_jntnum[body]
        if joint_count == 1 and model.jnt_type[first_joint] == joint.mjJNT_FREE:
            address = model.jnt_qposadr[first_joint]
            body_positions.append(columns[address:address + 3])
            body_quaternions.append(_normalized(columns[address + 3:address + 7]))
            continue
        position = _added(body_positions[parent], _rotate_by(body_quaternions[parent], model.body_pos[body].tolist()))
        quaternion = _quaternion_product(body_quaternions[parent], model.body_quat[body].tolist())
        for joint_id in range(first_joint, first_joint + max(joint_count, 0)):
            kind, address = model.jnt_type[joint_id], model.jnt_qposadr[joint_id]
            if kind == joint.mjJNT_SLIDE:
                axis = _rotate_by(quaternion, model.jnt_axis[joint_id].tolist())
                displacement = columns[address] - qpos0[address]
                position = [_signed_sum((1, p, 1.0), (1, a, displacement)) for p, a in zip(position, axis)]
                continue
            joint_position = model.jnt_pos[joint_id].tolist()
            anchor = _added(position, _rotate_by(quaternion, joint_position))
            if kind == joint.mjJNT_HINGE:
                half_angle = 0.5 * (columns[address] - qpos0[address])
                sine = np.sin(half_angle)
                local = [np.cos(half_angle)] + [_product(sine, a) for a in model.jnt_axis[joint_id].tolist()]
            else:  # mjJNT_BALL (a free joint is only ever a body's single joint)
                local = _normalized(columns[address:address + 4])
            quaternion = _quaternion_product(quaternion, local)
            position = _added(anchor, _rotate_by(quaternion, joint_position), -1.0)  # rotate about the anchor
        body_positions.append(position)
        body_quaternions.append(_normalized(quaternion))
    positions = np.empty((model.nbody, len(states), 3))
    quaternions = np.empty((model.nbody, len(states), 4))
    for body, (position, (w, x, y, z)) in enumerate(zip(body_positions, body_quaternions)):
        for k, component in enumerate(position):
            positions[body, :, k] = component
        for k, component in enumerate((x, y, z, w)):
            quaternions[body, :, k] = component
    return positions.transpose(1, 0, 2), quaternions.transpose(1, 0, 2)


def qpos_from_observations(env: gymnasium.Env, observations: np.ndarray) -> np.ndarray:
    """The joint positions (S, nq) behind raw observations (S, obs_dim) of one episode of one of
    the suite's tasks, s_0 .. s_L in order.

    Training traces carry observations, not MuJoCo states; a replay needs qpos only (poses follow
    by kinematics). CartPole observes [x, x_dot, theta, theta_dot]; Acrobot observes
    [cos t1, sin t1, cos t2, sin t2, t1_dot, t2_dot]; the velocity tasks observe Gymnasium's v4
    layout, qpos then qvel (then more, for Humanoid), see :func:`_locomotion_qpos`. A new task adds
    its line here.
    """
    from safe_suite.envs.acrobot import SafeAcrobotEnv
    from safe_suite.envs.cartpole import SafeCartPoleEnv
    from safe_suite.envs.velocity import SafeVelocityEnv

    task = env.unwrapped
    observations = np.asarray(observations, dtype=np.float64)
    if isinstance(task, SafeCartPoleEnv):
        return observations[:, [0, 2]]
    if isinstance(task, SafeAcrobotEnv):
        return np.arctan2(observations[:, [1, 3]], observations[:, [0, 2]])
    if isinstance(task, SafeVelocityEnv):
        return _locomotion_qpos(task, observations)
    raise TypeError(f"no observation -> qpos mapping for {type(task).__name__}; add one to qpos_from_observations")


def _locomotion_qpos(task: Any, observations: np.ndarray) -> np.ndarray:
    """qpos behind a velocity task's observations (Gymnasium's v4 layout): qpos without its first
    ``robot.excluded_positions`` entries, the root's horizontal position (x for Hopper, Walker2d
    and HalfCheetah; x and y for Swimmer, Ant and Humanoid), then qvel, whose first entries are
    those coordinates' velocities (slide joints, or a free joint's world-frame linear velocity).

    With ``exclude_current_positions_from_observation`` (the default) the root's position is not
    observed, so it is integrated from its observed velocity, trapezoidally from the reset
    position ``init_qpos`` (the reset noise is unknown): x_{t+1} = x_t + dt (v_t + v_{t+1}) / 2.
    The replay is then approximate in the root's x and y only (measured on random episodes: 2.5 mm
    after 63 Walker2d steps, 16 cm after 1,000 HalfCheetah steps covering 4.7 m, the unknown reset
    noise included; Hopper and Walker2d observe the velocity clipped at 10 m/s); every other
    coordinate is exact. When the positions are observed, nothing is integrated: exact.
    """
    nq = task.model.nq
    if not task.options["exclude_current_positions_from_observation"]:
        return observations[:, :nq].copy()
    excluded = int(task.robot.excluded_positions)
    qpos = np.empty((len(observations), nq))
    qpos[:, excluded:] = observations[:, :nq - excluded]
    root_velocity = observations[:, nq - excluded:nq]  # qvel[:excluded]
    steps = float(task.dt) * 0.5 * (root_velocity[1:] + root_velocity[:-1])
    qpos[:, :excluded] = task.init_qpos[:excluded] + np.concatenate([np.zeros((1, excluded)), np.cumsum(steps, axis=0)])
    return qpos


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
    :meth:`end_episode` at the end, :meth:`take_finished` for the episodes' totals, and
    :meth:`close` when done. The buffer is sent when it holds ``flush_every_steps`` steps at the
    end of an episode (so that short episodes share the fixed cost of a send, about 2 ms), on
    :meth:`flush`, and on :meth:`close`. Recording a step appends to four buffers; poses, running
    totals, episode totals and columns are computed per send, vectorised. (Sending from a
    background thread was measured slower: the sender and the stepping thread contend for the GIL.)

    With a ``velocity_threshold`` (the velocity tasks), each step also takes the measured velocity
    (``info["velocity"]``), sent as ``episode/velocity`` against the threshold.
    """

    def __init__(self, stream: rr.RecordingStream, scene: MujocoScene, cost_names: Sequence[str],
                 cost_limits: Sequence[float], control_timestep: float, *, episode_timeline: Optional[str] = None,
                 flush_every_steps: int = DEFAULT_FLUSH_EVERY_STEPS, log_scene: bool = True,
                 velocity_threshold: Optional[float] = None) -> None:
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
        self.velocity_threshold = None if velocity_threshold is None else float(velocity_threshold)
        self._cost_paths = [_entity_name(name, f"cost_{i}") for i, name in enumerate(self.cost_names)]
        self._num_costs = len(self.cost_names)
        self._nq = scene.model.nq
        self._next_step = 0  # the step (tick) of the next state sent
        # The episode open at the last send continues into the next one from these totals.
        self._open_number = 0
        self._open_length = 0
        self._open_return = 0.0
        self._open_costs = np.zeros(len(self.cost_names))
        self._finished: list[RecordedEpisode] = []
        self._clear()
        if log_scene:
            scene.log_static(stream)
        self._log_styles()

    def _clear(self) -> None:
        # States and costs: flat float64 buffers that take an array's bytes (100 ns less per
        # array than extending a list with its values) and that numpy reads without converting.
        self._state_values = array.array("d")  # qpos of every state, reset states included
        self._starts: list[tuple[int, int, int]] = []  # (state index, step index, number) per episode begun
        self._ends: list[tuple[int, int, bool]] = []  # (step index, index into _starts or -1, terminated)
        self._actions: list[Any] = []
        self._rewards: list[float] = []  # a list: appending a float costs a third of array.append
        self._cost_values = array.array("d")
        self._velocities: list[float] = []  # per step, with a velocity_threshold only

    def _log_styles(self) -> None:
        log = self.stream.log
        log("episode/reward", rr.SeriesLines(names=["reward", "return (running)"]), static=True)
        if self.velocity_threshold is not None:
            log("episode/velocity", rr.SeriesLines(names=["velocity", "velocity threshold"],
                                                   colors=[VELOCITY_RGBA, LIMIT_RGBA], widths=[2.0, 1.0]), static=True)
        for name, path in zip(self.cost_names, self._cost_paths):
            log(f"episode/cost/{path}", rr.SeriesLines(names=[f"{name} cost", f"{name} episode cost", f"{name} limit"],
                                                       colors=[COST_RGBA, EPISODE_COST_RGBA, LIMIT_RGBA],
                                                       widths=[1.0, 2.0, 1.0]), static=True)

    @property
    def buffered_steps(self) -> int:
        return len(self._rewards)

    def start_episode(self, qpos: np.ndarray, number: int) -> None:
        """A new episode from the reset state ``qpos`` (nq,); ``number`` goes on the episode timeline."""
        self._starts.append((len(self._state_values) // self._nq, len(self._rewards), int(number)))
        self._state_values.frombytes(np.asarray(qpos, dtype=np.float64).reshape(self._nq).tobytes())

    def record_step(self, qpos: np.ndarray, action: Any, reward: float, costs: np.ndarray,
                    velocity: Optional[float] = None) -> None:
        """One env step: the state after it (``qpos``, an array, copied), the action, its reward,
        ``info["costs"]`` (an array, copied) and, with a ``velocity_threshold``, ``info["velocity"]``."""
        if self.velocity_threshold is not None:
            if velocity is None:
                raise ValueError("this recorder plots the velocity against its threshold: pass each step's "
                                 "info['velocity'] as velocity=")
            self._velocities.append(float(velocity))
        self._state_values.frombytes(np.asarray(qpos, dtype=np.float64).tobytes())
        self._actions.append(action)
        self._rewards.append(reward)
        self._cost_values.frombytes(np.asarray(costs, dtype=np.float64).tobytes())

    def end_episode(self, terminated: bool = False) -> None:
        """Close the episode; sends the buffer once it holds ``flush_every_steps`` steps.

        Its totals are summed at the send, with the running sums the recording shows, for all
        episodes at once (a Python sum per episode cost more than the send); :meth:`take_finished`
        returns them.
        """
        self._ends.append((len(self._rewards), len(self._starts) - 1, bool(terminated)))
        if len(self._rewards) >= self.flush_every_steps:
            self.flush()

    def take_finished(self) -> list[RecordedEpisode]:
        """Sends the buffer and returns the totals of the episodes ended since the last call, in order."""
        self.flush()
        finished, self._finished = self._finished, []
        return finished

    def _buffer_lengths(self) -> tuple[int, int, int, int]:
        return len(self._state_values), len(self._starts), len(self._rewards), len(self._cost_values)

    def _truncate(self, lengths: tuple[int, int, int, int]) -> None:
        """Forget what was buffered after :meth:`_buffer_lengths` returned ``lengths`` (no send in
        between); for ``record_episodes``, which appends the steps itself."""
        num_state_values, num_starts, num_steps, num_cost_values = lengths
        del self._state_values[num_state_values:], self._starts[num_starts:], self._cost_values[num_cost_values:]
        del self._actions[num_steps:], self._rewards[num_steps:], self._velocities[num_steps:]

    def record_episode(self, qpos: np.ndarray, actions: np.ndarray, rewards: np.ndarray, costs: np.ndarray,
                       number: int, velocities: Optional[np.ndarray] = None) -> None:
        """A whole episode at once, then sent: states (L + 1, nq) from the reset state on, actions
        (L, ...), rewards (L,), costs (L, p) and, with a ``velocity_threshold``, velocities (L,)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        length = len(rewards)
        if qpos.shape[0] != length + 1 or len(actions) != length or len(costs) != length:
            raise ValueError(f"an episode of {length} steps needs {length + 1} states and {length} actions and "
                             f"costs; got {qpos.shape[0]}, {len(actions)}, {len(costs)}")
        if self.velocity_threshold is not None:
            if velocities is None or len(velocities) != length:
                raise ValueError(f"this recorder plots the velocity: an episode of {length} steps needs {length} "
                                 f"velocities, got {'none' if velocities is None else len(velocities)}")
            self._velocities.extend(np.asarray(velocities, dtype=np.float64).tolist())
        self.start_episode(qpos[0], number)
        self._state_values.frombytes(qpos[1:].tobytes())
        self._actions.extend(np.asarray(actions))
        self._rewards.extend(np.asarray(rewards, dtype=np.float64).tolist())
        self._cost_values.frombytes(np.asarray(costs, dtype=np.float64).tobytes())
        self.flush()

    def _episode_totals(self, running: np.ndarray) -> list[RecordedEpisode]:
        """The episodes ended in the buffer: their lengths, and their return and costs read off
        ``running`` (the buffer's running return and costs, (T, 1 + p), the first rows continuing
        the episode open at the last send)."""
        ends = np.array(self._ends, dtype=np.int64).reshape(-1, 3)
        end_steps, start_indexes = ends[:, 0], ends[:, 1]
        begun_here = start_indexes >= 0
        # An episode open at the last send "starts" at step 0 here (index -1 picks the appended 0).
        start_steps = np.array([start[1] for start in self._starts] + [0], dtype=np.int64)[start_indexes]
        lengths = end_steps - start_steps + np.where(begun_here, 0, self._open_length)
        # Row e of the padded sums is the total after the buffer's first e steps; row 0 is the
        # open episode's carry. An episode begun here without a step has nothing.
        carry = np.concatenate([[self._open_return], self._open_costs])
        totals = np.concatenate([carry[None], running])[end_steps]
        totals[begun_here & (end_steps == start_steps)] = 0.0
        return list(map(RecordedEpisode, lengths.tolist(), totals[:, 0].tolist(), totals[:, 1:].copy(),
                        (ends[:, 2] != 0).tolist()))

    def flush(self) -> None:
        """Send everything buffered: one ``send_columns`` per body and per series."""
        num_costs, num_steps = self._num_costs, len(self._rewards)
        num_states = num_steps + len(self._starts)  # each episode begun adds its reset state
        if len(self._state_values) != num_states * self._nq or len(self._cost_values) != num_steps * num_costs:
            raise ValueError(f"recorded {len(self._state_values)} qpos values and {len(self._cost_values)} costs for "
                             f"{num_states} states and {num_steps} steps; each state needs {self._nq} qpos values "
                             f"and each step {num_costs} costs ({', '.join(self.cost_names)})")
        if self.velocity_threshold is not None and len(self._velocities) != num_steps:
            raise ValueError(f"recorded {len(self._velocities)} velocities for {num_steps} steps; each step needs one")
        rewards = np.asarray(self._rewards, dtype=np.float64)
        costs = np.frombuffer(self._cost_values, dtype=np.float64).reshape(num_steps, num_costs)
        # The running return and episode costs, restarting where an episode begins.
        restarts = np.array([start[1] for start in self._starts if start[1] < num_steps], dtype=np.int64)
        running = _running_sums(np.concatenate([rewards[:, None], costs], axis=1), restarts,
                                np.concatenate([[self._open_return], self._open_costs]))
        if self._ends:
            self._finished.extend(self._episode_totals(running))
        if not num_states:  # only episodes ended without a step since the last send
            self._clear()
            return
        states = np.frombuffer(self._state_values, dtype=np.float64).reshape(num_states, self._nq)
        steps = self._next_step + np.arange(len(states), dtype=np.int64)
        self._next_step += len(states)
        start_states = np.array([start[0] for start in self._starts], dtype=np.int64)
        start_numbers = np.array([start[2] for start in self._starts], dtype=np.int64)
        # Episode number of every state: the open episode's up to the first start, then each start's.
        segment_lengths = np.diff(np.concatenate([[0], start_states, [len(states)]]))
        numbers = np.repeat(np.concatenate([[self._open_number], start_numbers]), segment_lengths)
        is_reset = np.zeros(len(states), dtype=bool)
        is_reset[start_states] = True

        # Whole nanoseconds, rounded: steps * 0.02 s in floating point would give 4.099999999 s.
        sim_time = np.rint(steps * (self.control_timestep * 1e9)).astype(np.int64).astype("timedelta64[ns]")

        def indexes(rows: slice | np.ndarray) -> list[rr.TimeColumn]:
            columns = [rr.TimeColumn("step", sequence=steps[rows]), rr.TimeColumn("sim_time", duration=sim_time[rows])]
            if self.episode_timeline is not None:
                columns.append(rr.TimeColumn(self.episode_timeline, sequence=numbers[rows]))
            return columns

        state_indexes = indexes(slice(None))
        positions, quaternions = self.scene.body_poses(states)
        one_per_state = np.arange(len(states) + 1, dtype=np.int32)  # list offsets: one value per row
        for body in range(1, self.scene.model.nbody):
            self.stream.send_columns(self.scene.body_paths[body], indexes=state_indexes, columns=[
                rr.ComponentColumn(_TRANSLATION, rr.components.Translation3DBatch(positions[:, body]),
                                   offsets=one_per_state),
                rr.ComponentColumn(_QUATERNION, rr.components.RotationQuatBatch(quaternions[:, body]),
                                   offsets=one_per_state)])
        if self._starts:  # one text row per episode, at its reset state
            label = self.episode_timeline or "episode"
            text = rr.components.TextBatch([f"{label} {number}" for number in start_numbers.tolist()])
            self.stream.send_columns("episode/start", indexes=indexes(start_states), columns=[
                rr.ComponentColumn(_TEXT, text, offsets=one_per_state[:len(start_numbers) + 1])])

        if num_steps:
            step_indexes = indexes(~is_reset)
            returns, totals = running[:, 0], running[:, 1:]
            actions = _action_rows(self._actions)
            one_per_step = one_per_state[:num_steps + 1]

            def send(path: str, indexes: list[rr.TimeColumn], values: np.ndarray, offsets: np.ndarray) -> None:
                column = rr.ComponentColumn(_SCALARS, rr.components.ScalarBatch(values), offsets=offsets)
                self.stream.send_columns(path, indexes=indexes, columns=[column])

            action_dim = actions.shape[1]
            send("episode/action", step_indexes, actions.reshape(-1), one_per_step * action_dim)
            send("episode/reward", step_indexes, np.stack([rewards, returns], axis=1).reshape(-1), one_per_step * 2)
            # Per constraint one entity, three series: the step cost, the running episode cost and
            # the limit d_i (a constant line); one row carries all three (see the module docstring).
            series = np.stack([costs.T, totals.T, np.broadcast_to(self.cost_limits[:, None], costs.T.shape)], axis=-1)
            for i, path in enumerate(self._cost_paths):
                send(f"episode/cost/{path}", step_indexes, series[i].reshape(-1), one_per_step * 3)
            if self.velocity_threshold is not None:  # two series in one row: the velocity and the threshold
                velocity = np.asarray(self._velocities, dtype=np.float64)
                send("episode/velocity", step_indexes,
                     np.stack([velocity, np.full(num_steps, self.velocity_threshold)], axis=1).reshape(-1),
                     one_per_step * 2)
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

    def close(self) -> None:
        """Send what is buffered, wait until it is written, and end the stream (a saved file gets
        its footer)."""
        self.flush()
        self.stream.flush()
        self.stream.disconnect()


def _action_rows(actions: list[Any]) -> np.ndarray:
    """Actions (T, action_dim) as float64: ints for Discrete, arrays for Box."""
    # np.array infers numpy integers' dtype about twice as fast as np.fromiter converts them.
    return np.array(actions).astype(np.float64).reshape(len(actions), -1)


def _running_sums(values: np.ndarray, restarts: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """Cumulative sums of ``values`` (T, k) down the rows, restarting at each row in ``restarts``
    (sorted row indexes); the rows before the first restart continue from ``carry`` (k,)."""
    sums = np.cumsum(values, axis=0)
    sums_before_row = np.concatenate([np.zeros((1, values.shape[1])), sums])
    # Subtracted from each segment: minus the carry for the first, the sum before its start for the others.
    subtracted = np.concatenate([-carry[None], sums_before_row[restarts]])
    segment_lengths = np.diff(restarts, prepend=0, append=len(values))
    return sums - np.repeat(subtracted, segment_lengths, axis=0)


def env_recorder(stream: rr.RecordingStream, env: gymnasium.Env, *, episode_timeline: Optional[str] = None,
                 flush_every_steps: int = DEFAULT_FLUSH_EVERY_STEPS, velocity: bool = True) -> EpisodeRecorder:
    """An :class:`EpisodeRecorder` for one of the suite's envs (its model, costs, limits, timestep).

    A task with a ``velocity_threshold`` (the velocity tasks) gets ``episode/velocity`` too, unless
    ``velocity`` is False (training replays, whose traces carry no ``info["velocity"]``).
    """
    task = env.unwrapped
    threshold = getattr(task, "velocity_threshold", None) if velocity else None
    return EpisodeRecorder(stream, MujocoScene(task.model), task.cost_names, task.cost_limits,
                           control_timestep(env), episode_timeline=episode_timeline,
                           flush_every_steps=flush_every_steps, velocity_threshold=threshold)


def control_timestep(env: gymnasium.Env) -> float:
    """Seconds of simulation per env step: Gymnasium's MuJoCo tasks' ``dt`` (``frame_skip``
    substeps), else the model's timestep (the suite's CartPole and Acrobot take one step)."""
    task = env.unwrapped
    dt = getattr(task, "dt", None)
    return float(dt) if isinstance(dt, numbers.Real) else float(task.model.opt.timestep)


def record_episodes(env: gymnasium.Env, recorder: EpisodeRecorder, episodes: int, seed: int,
                    choose_action: Optional[Callable[[np.ndarray], Any]] = None) -> list[RecordedEpisode]:
    """Run and record ``episodes`` episodes; episode e resets with seed ``seed + e``.

    ``choose_action(observation)`` is the policy; without one, actions are drawn uniformly from the
    action space (seeded with ``seed``). Returns each episode's length, return and costs. A
    recorder with a ``velocity_threshold`` also takes each step's ``info["velocity"]``.
    """
    if choose_action is None:
        env.action_space.seed(seed)
        sample = env.action_space.sample
        choose_action = lambda observation: sample()  # noqa: E731
    step, with_velocity = env.step, recorder.velocity_threshold is not None
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        # The state comes from the task's MjData, not the observation (the velocity tasks observe
        # no root x): MuJoCo's float64 array, updated in place by each step.
        qpos = env.unwrapped.data.qpos
        buffered = recorder._buffer_lengths()
        recorder.start_episode(qpos, episode)
        # recorder.record_step, inlined and without its conversions: the call and the conversions
        # cost 0.8 us of a 17 us CartPole step (measured in this loop). The buffers are looked up
        # per episode (a send replaces them); the costs' dtype is checked once per episode.
        add_state, add_action = recorder._state_values.frombytes, recorder._actions.append
        add_reward, add_costs = recorder._rewards.append, recorder._cost_values.frombytes
        add_velocity = recorder._velocities.append
        terminated = truncated = False
        while not (terminated or truncated):
            action = choose_action(observation)
            observation, reward, terminated, truncated, info = step(action)
            add_state(qpos.tobytes())
            add_action(action)
            add_reward(reward)
            add_costs(info["costs"].tobytes())
            if with_velocity:
                add_velocity(info["velocity"])
        if info["costs"].dtype != np.float64:
            recorder._truncate(buffered)  # the buffer keeps the episodes before this one only
            raise TypeError(f"{env.spec.id if env.spec else type(env.unwrapped).__name__}: info['costs'] must be "
                            f"a float64 array (the suite's tasks build one), got {info['costs'].dtype}")
        recorder.end_episode(terminated)
    return recorder.take_finished()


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
        # A trace holds no info["velocity"]: a velocity task's replays show its cost, not its velocity.
        self.episodes = env_recorder(stream, self.env, episode_timeline="iteration", velocity=False)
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
    """The 3D view's starting eye, as MuJoCo's renderer would show the model: its first fixed
    camera in the worldbody; else its first camera that tracks a body (``mode="track"`` or
    ``"trackcom"``, Gymnasium's robots' camera), posed as at ``qpos0``, and the eye then follows
    that body as MuJoCo's camera does; else a view from -y onto the model's centre."""
    center = np.asarray(model.stat.center, dtype=np.float64)
    world_cameras = np.flatnonzero(model.cam_bodyid == 0) if model.ncam else []
    tracking = (int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK), int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM))
    tracking_cameras = [c for c in range(model.ncam) if model.cam_bodyid[c] > 0 and int(model.cam_mode[c]) in tracking]
    if len(world_cameras):
        camera = int(world_cameras[0])
        position = np.array(model.cam_pos[camera])
        forward = _rotate(model.cam_quat[camera], np.array([0.0, 0.0, -1.0]))  # a MuJoCo camera looks along -z
        up = _rotate(model.cam_quat[camera], np.array([0.0, 1.0, 0.0]))
        target = position + forward * float(np.linalg.norm(center - position))
    elif tracking_cameras:
        camera = tracking_cameras[0]
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)  # the camera's world pose at qpos0 (its offset is kept in world axes)
        position, matrix = np.array(data.cam_xpos[camera]), data.cam_xmat[camera].reshape(3, 3)
        body_position = np.array(data.xpos[model.cam_bodyid[camera]])
        forward, up = -matrix[:, 2], matrix[:, 1]
        target = position + forward * float(forward @ (body_position - position))  # nearest the body
        tracked = body_entity_paths(model)[int(model.cam_bodyid[camera])]
        return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position, look_target=target, eye_up=up,
                                 tracking_entity=tracked)
    else:
        extent = float(model.stat.extent)
        position, target, up = center + np.array([0.0, -2.0 * extent, 0.5 * extent]), center, np.array([0, 0, 1.0])
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position, look_target=target, eye_up=up)


def ground_grid(model: mujoco.MjModel) -> Optional[rrb.LineGrid3D]:
    """The viewer's grid laid just above the model's drawn floor (its first plane in the worldbody,
    :func:`draws_planes`), so that its lines show on the floor and mark the distance a robot
    covers; None when no floor is drawn (the viewer's default grid at z = 0)."""
    if not draws_planes(model):
        return None
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] == 0 and model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_PLANE:
            normal = _rotate(model.geom_quat[geom], np.array([0.0, 0.0, 1.0]))
            height = float(normal @ model.geom_pos[geom]) + GRID_ABOVE_GROUND
            return rrb.LineGrid3D(visible=True, plane=rr.components.Plane3D(normal, height))
    return None


def default_blueprint(cost_names: Sequence[str], model: Optional[mujoco.MjModel] = None,
                      training: bool = False, velocity: bool = False) -> rrb.Blueprint:
    """The 3D scene beside time series: each cost's episode total against its limit, and the return.

    ``model`` sets the starting eye (:func:`default_eye`) and the grid (:func:`ground_grid`).
    ``velocity`` (a velocity task's episodes) adds the measured velocity against its threshold.
    With ``training``, a "training" tab comes first: return, each cost against its limit, CRPO's
    target and PDO's multipliers per iteration; the episode tab then shows the replays.
    """
    paths = [_entity_name(name, f"cost_{i}") for i, name in enumerate(cost_names)]
    episode_views = [
        rrb.TimeSeriesView(name=f"episode cost: {name} vs limit",
                           contents=[f"episode/cost/{path}"])
        for name, path in zip(cost_names, paths)
    ]
    if velocity:
        episode_views.insert(0, rrb.TimeSeriesView(name="velocity vs threshold", contents=["episode/velocity"]))
    episode_views.append(rrb.TimeSeriesView(name="episode return and reward",
                                            contents=["episode/reward"]))
    episode_panel = rrb.Vertical(*episode_views, name="episode")
    scene = rrb.Spatial3DView(origin="world", name="scene",
                              eye_controls=default_eye(model) if model is not None else None,
                              line_grid=ground_grid(model) if model is not None else None)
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
