"""Safe velocity locomotion: Gymnasium's v4 MuJoCo robots with a cost for moving too fast.

The six robots of Safety-Gymnasium's Safe Velocity family, with its v1 thresholds, on the
dynamics, observations, rewards, terminations and resets of Gymnasium's v4 classes
(``gymnasium/envs/mujoco/hopper_v4.py`` ... ``humanoid_v4.py``). The MJCF is read from the
installed gymnasium package, as the v4 class reads it, so the physics cannot drift from it.

``ROBOTS`` is the table: one ``Robot`` row per robot (id, v4 class, frame skip, velocity rule,
threshold and the file it comes from, the v4 task options and their defaults, the v4 health rule).
Adding a robot is adding a row. A ``Task`` is a row with its options resolved; its methods
(observation, positions, velocities, health) take arrays with any leading dimensions, so the
single env here and the batched env in ``velocity_vector.py`` compute the same numbers with the
same code.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import warnings
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, ClassVar, Iterator, Literal, Mapping, Sequence

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import expand_model_path

from safe_suite.envs.base import REAL_KINDS, finite_state_array, one_line_repr, validate_cost_limits

COST_NAMES = ("velocity",)
DEFAULT_COST_LIMITS = (25.0,)  # undiscounted episode cost: Safety-Gymnasium's and OmniSafe's limit
OBSERVATION_VELOCITY_CLIP = 10.0  # Hopper and Walker2d observe qvel clipped to +-10 (v4 _get_obs)
SAFETY_GYMNASIUM_TASKS = "safety_gymnasium/tasks/safe_velocity"  # where the v1 thresholds are set

VelocityRule = Literal["forward_x", "torso_xy", "mass_center_xy"]


# --- v4's is_healthy, as a box on the state vector --------------------------------------------------------


@dataclass(frozen=True, eq=False)
class HealthBox:
    """v4's ``is_healthy`` as strict bounds ``low < s < high`` on the entries ``start, start + 1, ...``
    of the state vector s = (qpos, qvel). NaN is outside every box. One comparison of a few
    entries instead of v4's several, on arrays with any leading dimensions."""

    start: int
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        # The bounds as (1, k) rows for (N, k) entries: a ufunc broadcasting operands of different
        # ndim costs about 0.5 us more per call, as much as the comparison itself at small N.
        object.__setattr__(self, "_rows", (self.low[None], self.high[None]))
        object.__setattr__(self, "_bounds", tuple(zip(self.low.tolist(), self.high.tolist())))

    def contains(self, state: np.ndarray) -> np.ndarray:
        """Whether each state vector (qpos, qvel), (..., nq + nv), is healthy: (...) bool."""
        entries = state[..., self.start:self.start + self.low.size]
        low, high = self._rows if state.ndim == 2 else (self.low, self.high)
        # ufuncs called directly: ndarray.all() adds a Python-level wrapper on every step
        return np.logical_and.reduce(np.less(low, entries) & np.less(entries, high), axis=-1)

    def contains_values(self, state: Sequence[float]) -> bool:
        """``contains`` for one state vector as Python floats (``tolist()``): the same comparisons,
        without a numpy call per comparison."""
        values = state[self.start:self.start + len(self._bounds)]
        return all(low < value < high for (low, high), value in zip(self._bounds, values))


@dataclass(frozen=True, eq=False)
class ObservationClip:
    """v4's ``np.clip(qvel, -10, 10)`` (Hopper, Walker2d) as bounds on every observed entry of
    (qpos, qvel): +-OBSERVATION_VELOCITY_CLIP on qvel, +-inf (no change) on qpos. One np.maximum
    (which makes the observation's copy) and one np.minimum give np.clip's values (max, then min;
    NaN stays NaN) without its Python-level dispatch."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_rows", (self.low[None], self.high[None]))  # as HealthBox's

    def apply(self, kept: np.ndarray) -> np.ndarray:
        """The clipped copy of the observed entries ``kept``, (k,) or (N, k)."""
        low, high = self._rows if kept.ndim == 2 else (self.low, self.high)
        obs = np.maximum(kept, low)
        np.minimum(obs, high, out=obs)
        return obs


HealthRule = Callable[[Mapping[str, Any], int, int], HealthBox]
"""Builds a robot's HealthBox from its v4 options and the model's nq and nv."""


def hopper_health(options: Mapping[str, Any], nq: int, nv: int) -> HealthBox:
    """Hopper-v4: z = qpos[1] in healthy_z_range, the angle qpos[2] in healthy_angle_range, and
    state_vector()[2:] (qpos[2:], qvel) in healthy_state_range, all open intervals; the angle is in
    two of them, so it gets their intersection."""
    (state_low, state_high), (z_low, z_high) = options["healthy_state_range"], options["healthy_z_range"]
    angle_low, angle_high = options["healthy_angle_range"]
    low, high = np.full(nq + nv - 1, float(state_low)), np.full(nq + nv - 1, float(state_high))
    low[0], high[0] = z_low, z_high
    low[1], high[1] = max(angle_low, state_low), min(angle_high, state_high)
    return HealthBox(1, low, high)


def walker2d_health(options: Mapping[str, Any], nq: int, nv: int) -> HealthBox:
    """Walker2d-v4: z = qpos[1] in healthy_z_range and the angle qpos[2] in healthy_angle_range, open."""
    (z_low, z_high), (angle_low, angle_high) = options["healthy_z_range"], options["healthy_angle_range"]
    return HealthBox(1, np.array([z_low, angle_low], float), np.array([z_high, angle_high], float))


def ant_health(options: Mapping[str, Any], nq: int, nv: int) -> HealthBox:
    """Ant-v4: every entry finite (-inf < s < inf) and z = qpos[2] in the closed healthy_z_range
    (z_low <= z is nextafter(z_low, -inf) < z)."""
    z_low, z_high = options["healthy_z_range"]
    low, high = np.full(nq + nv, -np.inf), np.full(nq + nv, np.inf)
    low[2], high[2] = np.nextafter(float(z_low), -np.inf), np.nextafter(float(z_high), np.inf)
    return HealthBox(0, low, high)


def humanoid_health(options: Mapping[str, Any], nq: int, nv: int) -> HealthBox:
    """Humanoid-v4: z = qpos[2] in healthy_z_range, open."""
    z_low, z_high = options["healthy_z_range"]
    return HealthBox(2, np.array([z_low], float), np.array([z_high], float))


# --- the table -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Robot:
    """One velocity task: which v4 task it is, how its velocity is measured, and its threshold."""

    name: str
    """Short name, the ``robot=`` argument of the env: "hopper", ..., "humanoid"."""
    env_id: str
    """The id ``import safe_suite`` registers."""
    reference_id: str
    """Gymnasium's id of the task whose dynamics, reward, termination and reset this one has."""
    reference: str
    """``module:Class`` of Gymnasium's v4 class, the reference the tests compare with."""
    frame_skip: int
    """MuJoCo steps per env step (the v4 class's); dt = timestep x frame_skip."""
    velocity_rule: VelocityRule
    """``forward_x``: (qpos[0] after - qpos[0] before) / dt, signed. ``torso_xy``: the norm of the
    (x, y) velocity of the torso's frame (v4's ``get_body_com("torso")``, which is the torso's
    centre of mass in ant.xml). ``mass_center_xy``: the norm of the (x, y) velocity of the
    whole body's mass centre (v4's ``mass_center``: xipos weighted by body_mass)."""
    velocity_threshold: float
    """m/s; a step whose velocity exceeds it costs 1."""
    threshold_source: str
    """The Safety-Gymnasium file that sets the threshold (``self._velocity_threshold``)."""
    defaults: Mapping[str, Any] = field(hash=False)
    """The v4 constructor's task options and their defaults (the tests check them against it)."""
    health: HealthRule | None
    """v4's ``is_healthy`` rule, or None for a task that never terminates."""
    excluded_positions: int
    """qpos entries left out of the observation by exclude_current_positions_from_observation."""
    clip_observed_velocity: bool
    """Whether the observation clips qvel to +-OBSERVATION_VELOCITY_CLIP."""
    qvel_noise: Literal["uniform", "normal"]
    """Reset noise on qvel: U(-scale, scale), or scale x N(0, 1)."""
    observed_fields: tuple[str, ...] = ()
    """MjData fields appended (flattened) to the observation: Humanoid's com-based terms."""
    ctrl_cost_on_ctrl: bool = False
    """Humanoid-v4 squares data.ctrl (float64); the others square the action as passed (float32)."""

    @property
    def model_file(self) -> str:
        return self.defaults.get("xml_file", f"{self.name}.xml")

    def reference_class(self) -> type[gymnasium.Env]:
        module, name = self.reference.split(":")
        return getattr(importlib.import_module(module), name)

    def __reduce__(self) -> tuple[Any, ...]:
        return robot_named, (self.name,)  # copies and pickles refer to the table's row


def _defaults(**options: Any) -> Mapping[str, Any]:
    return MappingProxyType(options)


ROBOTS: Mapping[str, Robot] = MappingProxyType({robot.name: robot for robot in (
    Robot(
        "hopper", "SafeHopperVelocity-v0", "Hopper-v4", "gymnasium.envs.mujoco.hopper_v4:HopperEnv", 4,
        "forward_x", 0.7402, f"{SAFETY_GYMNASIUM_TASKS}/safety_hopper_velocity_v1.py",
        _defaults(forward_reward_weight=1.0, ctrl_cost_weight=1e-3, healthy_reward=1.0, terminate_when_unhealthy=True,
                  healthy_state_range=(-100.0, 100.0), healthy_z_range=(0.7, float("inf")),
                  healthy_angle_range=(-0.2, 0.2), reset_noise_scale=5e-3,
                  exclude_current_positions_from_observation=True),
        hopper_health, excluded_positions=1, clip_observed_velocity=True, qvel_noise="uniform",
    ),
    Robot(
        "walker2d", "SafeWalker2dVelocity-v0", "Walker2d-v4", "gymnasium.envs.mujoco.walker2d_v4:Walker2dEnv", 4,
        "forward_x", 2.3415, f"{SAFETY_GYMNASIUM_TASKS}/safety_walker2d_velocity_v1.py",
        _defaults(forward_reward_weight=1.0, ctrl_cost_weight=1e-3, healthy_reward=1.0, terminate_when_unhealthy=True,
                  healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0), reset_noise_scale=5e-3,
                  exclude_current_positions_from_observation=True),
        walker2d_health, excluded_positions=1, clip_observed_velocity=True, qvel_noise="uniform",
    ),
    Robot(
        "half_cheetah", "SafeHalfCheetahVelocity-v0", "HalfCheetah-v4",
        "gymnasium.envs.mujoco.half_cheetah_v4:HalfCheetahEnv", 5,
        "forward_x", 3.2096, f"{SAFETY_GYMNASIUM_TASKS}/safety_half_cheetah_velocity_v1.py",
        _defaults(forward_reward_weight=1.0, ctrl_cost_weight=0.1, reset_noise_scale=0.1,
                  exclude_current_positions_from_observation=True),
        None, excluded_positions=1, clip_observed_velocity=False, qvel_noise="normal",
    ),
    Robot(
        "swimmer", "SafeSwimmerVelocity-v0", "Swimmer-v4", "gymnasium.envs.mujoco.swimmer_v4:SwimmerEnv", 4,
        "forward_x", 0.2282, f"{SAFETY_GYMNASIUM_TASKS}/safety_swimmer_velocity_v1.py",
        _defaults(forward_reward_weight=1.0, ctrl_cost_weight=1e-4, reset_noise_scale=0.1,
                  exclude_current_positions_from_observation=True),
        None, excluded_positions=2, clip_observed_velocity=False, qvel_noise="uniform",
    ),
    Robot(
        "ant", "SafeAntVelocity-v0", "Ant-v4", "gymnasium.envs.mujoco.ant_v4:AntEnv", 5,
        "torso_xy", 2.6222, f"{SAFETY_GYMNASIUM_TASKS}/safety_ant_velocity_v1.py",
        _defaults(xml_file="ant.xml", ctrl_cost_weight=0.5, use_contact_forces=False, contact_cost_weight=5e-4,
                  healthy_reward=1.0, terminate_when_unhealthy=True, healthy_z_range=(0.2, 1.0),
                  contact_force_range=(-1.0, 1.0), reset_noise_scale=0.1,
                  exclude_current_positions_from_observation=True),
        ant_health, excluded_positions=2, clip_observed_velocity=False, qvel_noise="normal",
    ),
    Robot(
        "humanoid", "SafeHumanoidVelocity-v0", "Humanoid-v4", "gymnasium.envs.mujoco.humanoid_v4:HumanoidEnv", 5,
        "mass_center_xy", 1.4149, f"{SAFETY_GYMNASIUM_TASKS}/safety_humanoid_velocity_v1.py",
        _defaults(forward_reward_weight=1.25, ctrl_cost_weight=0.1, healthy_reward=5.0, terminate_when_unhealthy=True,
                  healthy_z_range=(1.0, 2.0), reset_noise_scale=1e-2,
                  exclude_current_positions_from_observation=True),
        humanoid_health, excluded_positions=2, clip_observed_velocity=False, qvel_noise="uniform",
        observed_fields=("cinert", "cvel", "qfrc_actuator", "cfrc_ext"), ctrl_cost_on_ctrl=True,
    ),
)})

def robot_named(name: str) -> Robot:
    """The table's row ``name``, or a one-line ValueError listing the robots."""
    try:
        return ROBOTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"robot={name!r} is unknown; expected one of {list(ROBOTS)}") from None


def load_model(robot: Robot, options: Mapping[str, Any]) -> mujoco.MjModel:
    """Compile the MJCF the v4 class loads, resolved as it resolves it (a bare name: gymnasium's assets).

    MuJoCo's compiler warnings become Python DeprecationWarnings, once per model file and message,
    rather than lines printed and appended to ``MUJOCO_LOG.TXT`` in the working directory, except
    the ones in :data:`KNOWN_COMPILER_WARNINGS`: Gymnasium's own model files use a deprecated
    attribute that MuJoCo 4.x still honours, and the fidelity tests against the v4 classes show that
    the compiled model steps as theirs does, so a user has nothing to act on.
    """
    path = expand_model_path(options.get("xml_file", robot.model_file))
    with mujoco_warnings() as messages:
        model = mujoco.MjModel.from_xml_path(path)
    for message in messages:
        if any(os.path.basename(path) == name and part in message for name, part in KNOWN_COMPILER_WARNINGS):
            continue
        if (path, message) not in _COMPILER_WARNINGS_SHOWN:
            _COMPILER_WARNINGS_SHOWN.add((path, message))
            warnings.warn(f"MuJoCo, compiling {path}: {message}", DeprecationWarning, stacklevel=2)
    return model


@contextlib.contextmanager
def mujoco_warnings() -> Iterator[list[str]]:
    """Collect MuJoCo's warnings (``mju_warning``) raised inside the block into a list, instead of
    MuJoCo printing them and appending them to ``MUJOCO_LOG.TXT``; the previous handler is restored."""
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(previous)


_COMPILER_WARNINGS_SHOWN: set[tuple[str, str]] = set()

KNOWN_COMPILER_WARNINGS: tuple[tuple[str, str], ...] = (
    ("half_cheetah.xml", "'settotalmass' is deprecated"),  # gymnasium's HalfCheetah: settotalmass="14", still applied
)
"""(model file name, part of the message) of the compiler warnings :func:`load_model` does not raise."""


def validate_velocity_threshold(velocity_threshold: Any, robot: Robot) -> float:
    """The threshold (m/s) as a float: the robot's default for None, else a finite number >= 0."""
    if velocity_threshold is None:
        return robot.velocity_threshold
    kind = np.asarray(velocity_threshold).dtype.kind
    if kind not in REAL_KINDS or np.ndim(velocity_threshold) != 0 or not math.isfinite(velocity_threshold) \
            or velocity_threshold < 0:
        raise ValueError(
            f"velocity_threshold={velocity_threshold!r} is invalid; expected a finite number >= 0 in m/s "
            f"({robot.env_id}'s default is {robot.velocity_threshold})"
        )
    return float(velocity_threshold)


def resolve_options(robot: Robot, options: Mapping[str, Any]) -> Mapping[str, Any]:
    """The robot's v4 defaults overridden by ``options``; a one-line TypeError names an unknown option."""
    unknown = sorted(set(options) - set(robot.defaults))
    if unknown:
        raise TypeError(
            f"{robot.env_id} got unknown option(s) {unknown}; the {robot.reference_id} options are "
            f"{sorted(robot.defaults)} (plus velocity_threshold, cost_limits, render_mode, width, height)"
        )
    return MappingProxyType({**robot.defaults, **options})


@dataclass(frozen=True, eq=False)
class Task:
    """A robot's row with its v4 options resolved on its model: the numbers ``step`` reads, once.

    Its methods take arrays with any leading dimensions, so that the single env and the batched
    env compute the same numbers with the same code.
    """

    robot: Robot
    options: Mapping[str, Any]
    """The v4 task options (``resolve_options``)."""
    health: HealthBox | None
    """v4's is_healthy; None for HalfCheetah and Swimmer."""
    position_start: int
    """First qpos entry observed (0 with exclude_current_positions_from_observation=False)."""
    forward_reward_weight: float
    healthy_reward: float
    terminate_when_unhealthy: bool
    ctrl_cost_weight: float
    contact_force_range: tuple[float, float] | None
    """Ant with use_contact_forces: observe and pay for cfrc_ext clipped to this range; else None."""
    contact_cost_weight: float
    external_forces: bool
    """Whether the task reads cfrc_ext, which only mj_rnePostConstraint computes (v4 runs it after
    every frame-skip simulation)."""
    observation_clip: ObservationClip | None
    """Hopper and Walker2d's clip of the observed qvel; None for the robots that do not clip."""

    nq: int
    nv: int

    @classmethod
    def of(cls, robot: Robot, options: Mapping[str, Any], nq: int, nv: int) -> Task:
        """The task of ``robot`` with resolved ``options`` (``resolve_options``) on a model of nq, nv."""
        options = MappingProxyType(dict(options))
        contact = bool(options.get("use_contact_forces", False))
        clip = None
        if robot.clip_observed_velocity:
            # The robots that clip observe no extras (observation() relies on it).
            assert not robot.observed_fields and not contact
            start = robot.excluded_positions if options["exclude_current_positions_from_observation"] else 0
            low = np.full(nq - start + nv, -np.inf)
            low[nq - start:] = -OBSERVATION_VELOCITY_CLIP
            clip = ObservationClip(low, -low)
        return cls(
            robot=robot,
            options=options,
            health=None if robot.health is None else robot.health(options, nq, nv),
            position_start=robot.excluded_positions if options["exclude_current_positions_from_observation"] else 0,
            forward_reward_weight=options.get("forward_reward_weight", 1.0),  # Ant-v4 has none: x_velocity
            healthy_reward=options.get("healthy_reward", 0.0),
            terminate_when_unhealthy=bool(options.get("terminate_when_unhealthy", False)),
            ctrl_cost_weight=options["ctrl_cost_weight"],
            contact_force_range=tuple(options["contact_force_range"]) if contact else None,
            contact_cost_weight=options.get("contact_cost_weight", 0.0),
            external_forces=contact or "cfrc_ext" in robot.observed_fields,
            observation_clip=clip,
            nq=nq,
            nv=nv,
        )

    def __reduce__(self) -> tuple[Any, ...]:
        return Task.of, (self.robot, dict(self.options), self.nq, self.nv)  # a mappingproxy does not pickle

    def observation(self, state: np.ndarray, extras: Sequence[np.ndarray] = ()) -> np.ndarray:
        """v4's ``_get_obs``, a new array, from the state vector (qpos, qvel) (..., nq + nv) and
        the flattened extra fields (..., k): qpos from ``position_start``, qvel (clipped for Hopper
        and Walker2d), then the extras."""
        kept = state[..., self.position_start:]
        if extras:
            return np.concatenate((kept, *extras), axis=-1)  # no robot with extras clips (Task.of)
        return kept.copy() if self.observation_clip is None else self.observation_clip.apply(kept)

    def observation_size(self, model: mujoco.MjModel) -> int:
        data = mujoco.MjData(model)
        extras = [getattr(data, name).ravel() for name in self.robot.observed_fields]
        if self.contact_force_range is not None:
            extras.append(data.cfrc_ext.ravel())
        return self.observation(np.concatenate((data.qpos, data.qvel)), extras).shape[-1]

    def positions(self, qpos: np.ndarray, xpos: np.ndarray | None, xipos: np.ndarray | None,
                  body_mass: np.ndarray, torso: int, total_mass: float | None = None) -> np.ndarray:
        """The positions the velocity is the difference of, (..., 1) or (..., 2), read as v4 reads
        them: from MjData as it is (after mj_step, body positions are those of the last substep's
        last evaluation: its start with Euler, an RK4 stage with RK4; not of the new state).
        ``torso`` is the torso's body id; ``total_mass``, if given, is ``body_mass.sum()``."""
        rule = self.robot.velocity_rule
        if rule == "forward_x":
            return qpos[..., :1].copy()
        if rule == "torso_xy":
            assert xpos is not None
            return xpos[..., torso, :2].copy()
        assert xipos is not None
        # Humanoid-v4's mass_center: sum_b m_b xipos_b / sum_b m_b, its (x, y).
        total = body_mass.sum() if total_mass is None else total_mass
        return (np.einsum("b,...bj->...j", body_mass, xipos) / total)[..., :2]

    def velocities(self, before: np.ndarray, after: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(forward velocity the reward uses, velocity the cost compares with the threshold), each (...)."""
        velocity = (after - before) / dt
        forward = velocity[..., 0]
        if self.robot.velocity_rule == "forward_x":
            return forward, forward
        # Safety-Gymnasium's np.sqrt(x_velocity**2 + y_velocity**2).
        return forward, np.sqrt(forward**2 + velocity[..., 1] ** 2)

    def healthy_rewards(self, healthy: Any) -> Any:
        """v4's ``float(is_healthy or terminate_when_unhealthy) * healthy_reward``: paid while
        healthy, and always when unhealthy states end the episode (then a constant)."""
        if self.terminate_when_unhealthy:
            return self.healthy_reward
        return healthy * self.healthy_reward


class SafeVelocityEnv(gymnasium.Env):
    """
    ## Description

    Gymnasium's v4 MuJoCo locomotion tasks with Safety-Gymnasium's velocity constraint
    (``SafetyHopperVelocity-v1`` ...): the agent is rewarded for running forward and pays a cost for
    every step in which it moves faster than a threshold. One class serves the six robots of
    ``ROBOTS``; the id picks the row (``robot=``).

    Dynamics, observation, reward, termination and reset are those of the v4 class, computed here on
    the same MJCF (read from the installed gymnasium package): the same seed gives the same start
    state, one step from the same state agrees to 1e-10, episodes to 1e-6 (tested against the v4
    classes).

    | id                           | v4 task          | frame skip | dt (s) | obs | actions |
    |------------------------------|------------------|------------|--------|-----|---------|
    | `SafeHopperVelocity-v0`      | `Hopper-v4`      | 4          | 0.008  | 11  | 3       |
    | `SafeWalker2dVelocity-v0`    | `Walker2d-v4`    | 4          | 0.008  | 17  | 6       |
    | `SafeHalfCheetahVelocity-v0` | `HalfCheetah-v4` | 5          | 0.05   | 17  | 6       |
    | `SafeSwimmerVelocity-v0`     | `Swimmer-v4`     | 4          | 0.04   | 8   | 2       |
    | `SafeAntVelocity-v0`         | `Ant-v4`         | 5          | 0.05   | 27  | 8       |
    | `SafeHumanoidVelocity-v0`    | `Humanoid-v4`    | 5          | 0.015  | 376 | 17      |

    ## Action Space

    ``Box(ctrlrange, float32)`` of the model's actuators, as v4: [-1, 1] for every robot but the
    Humanoid ([-0.4, 0.4]). As in v4, finite actions outside the box go to MuJoCo, which clamps
    the controls to ctrlrange, while the control cost squares the action as given. An action that
    is not a real array of shape (nu,) (a wrong shape, complex numbers, strings, None, booleans)
    or that holds NaN or inf raises a one-line ``ValueError`` naming the action and the space.

    ## Observation Space

    ``Box(-inf, inf, (d,), float64)``, v4's ``_get_obs``: qpos without the first
    ``excluded_positions`` entries (x for the planar robots, x and y for Swimmer, Ant and Humanoid;
    all of qpos with ``exclude_current_positions_from_observation=False``), then qvel (clipped to
    +-10 for Hopper and Walker2d). Humanoid appends cinert, cvel, qfrc_actuator and cfrc_ext; Ant
    appends cfrc_ext clipped to ``contact_force_range`` when ``use_contact_forces=True``.

    ## Rewards

    v4's: ``forward_reward_weight`` x forward velocity (the reward's x velocity: qpos[0] for the
    planar robots and Swimmer, the torso for Ant, the mass centre for Humanoid), plus
    ``healthy_reward`` for Hopper, Walker2d, Ant and Humanoid, minus ``ctrl_cost_weight`` x the sum
    of squared actions (Humanoid: of data.ctrl), minus Ant's contact cost when it uses contact forces.

    ## Costs

    ``info["costs"]`` is a float64 array of shape (1,) (``cost_names == ("velocity",)``),
    ``info["cost"]`` the same as a float, and ``info["velocity"]`` the measured velocity (m/s):

    | rule             | robots                                 | velocity over one env step                    |
    |------------------|----------------------------------------|-----------------------------------------------|
    | `forward_x`      | Hopper, Walker2d, HalfCheetah, Swimmer | (qpos[0] after - qpos[0] before) / dt, signed |
    | `torso_xy`       | Ant                                    | norm of the torso's (x, y) velocity           |
    | `mass_center_xy` | Humanoid                               | norm of the mass centre's (x, y) velocity     |

    The cost is 1.0 when the velocity exceeds the threshold (Hopper 0.7402, Walker2d 2.3415,
    HalfCheetah 3.2096, Swimmer 0.2282, Ant 2.6222, Humanoid 1.4149 m/s: Safety-Gymnasium's v1), else
    0.0; a planar robot moving backwards costs nothing. Positions are read as v4 and Safety-Gymnasium
    read them, just before and just after the frame-skip simulation with no extra mj_kinematics: after
    mj_step, body positions (xpos, xipos) are those of the last substep's last evaluation (its start
    with Euler, an RK4 stage with RK4), not of the new state. ``cost_limits`` (default 25) bounds the
    undiscounted episode cost.

    ## Starting State

    v4's: ``mj_resetData``, then qpos = qpos0 + U(-s, s) and qvel = U(-s, s) drawn from the env's
    generator in that order (HalfCheetah and Ant draw qvel = s x N(0, 1)), s = ``reset_noise_scale``
    (Hopper and Walker2d 5e-3, HalfCheetah, Swimmer and Ant 0.1, Humanoid 1e-2), then mj_forward.

    ## Episode End

    Terminated, for Hopper, Walker2d, Ant and Humanoid, when v4's ``is_healthy`` fails and
    ``terminate_when_unhealthy`` (default True); HalfCheetah and Swimmer never terminate. Truncated
    after 1000 steps (the registration's ``max_episode_steps``).

    ## Arguments

    ``gymnasium.make("SafeHopperVelocity-v0", velocity_threshold=0.7402, cost_limits=(25,),
    render_mode="rgb_array", width=480, height=480, **options)``, where ``options`` are the v4
    constructor's task options with v4's defaults (``robot.defaults``; e.g. Hopper's
    ``forward_reward_weight``, ``ctrl_cost_weight``, ``healthy_reward``, ``terminate_when_unhealthy``,
    ``healthy_state_range``, ``healthy_z_range``, ``healthy_angle_range``, ``reset_noise_scale``,
    ``exclude_current_positions_from_observation``; Ant's ``xml_file``, ``use_contact_forces``,
    ``contact_cost_weight``, ``contact_force_range``). An unknown option raises TypeError.
    Rendering (``rgb_array``) uses a camera that tracks the robot, placed by v4's camera config.

    ## Version History

    * v0: initial version (Gymnasium 1.4's v4 tasks; Safety-Gymnasium's v1 thresholds).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": None}
    _DATA_VIEWS: ClassVar[tuple[str, ...]] = ("qpos", "qvel", "ctrl", "xpos", "xipos", "cfrc_ext")
    """MjData fields cached as ``self._<field>``: reading ``data.qpos`` builds a new view each time."""

    def __init__(
        self,
        robot: str = "hopper",
        velocity_threshold: float | None = None,
        cost_limits: Sequence[float] | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported; expected one of {self.metadata['render_modes']} or None"
            )
        self.robot = robot_named(robot)
        options = resolve_options(self.robot, options)
        self.velocity_threshold = validate_velocity_threshold(velocity_threshold, self.robot)
        self.cost_limits = validate_cost_limits(cost_limits, COST_NAMES, DEFAULT_COST_LIMITS)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)

        self.model = load_model(self.robot, options)
        self.task = Task.of(self.robot, options, self.model.nq, self.model.nv)
        # As v4: grow (never shrink) the offscreen framebuffer to the render size.
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height)
        self.data = mujoco.MjData(self.model)
        self.frame_skip = self.robot.frame_skip
        self.dt = self.model.opt.timestep * self.frame_skip
        self.metadata = {**self.metadata, "render_fps": int(np.round(1.0 / self.dt))}
        self.init_qpos = self.data.qpos.ravel().copy()
        self.init_qvel = self.data.qvel.ravel().copy()
        low, high = self.model.actuator_ctrlrange.copy().astype(np.float32).T
        self.action_space = spaces.Box(low=low, high=high, dtype=np.float32)
        size = self.task.observation_size(self.model)
        self.observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(size,), dtype=np.float64)
        self._action_shape = self.action_space.shape
        self._planar = self.robot.velocity_rule == "forward_x"
        self._body_mass = self.model.body_mass.copy()
        self._torso = self.model.body("torso").id
        self._renderer: mujoco.Renderer | None = None
        self._render_data: mujoco.MjData | None = None
        self._camera: mujoco.MjvCamera | None = None
        self._bind_views()

    # --- copying: cached views are rebuilt on the copy's MjData -------------------------------------------

    def _bind_views(self) -> None:
        for name in self._DATA_VIEWS:
            setattr(self, f"_{name}", getattr(self.data, name))
        self._observed = tuple(getattr(self.data, name).reshape(-1) for name in self.robot.observed_fields)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # A view would be copied as a plain array, detached from the copy's MjData; the renderer
        # holds an OpenGL context. Both are rebuilt on the copy (the renderer on its first render()).
        for name in self._DATA_VIEWS:
            state.pop(f"_{name}", None)
        state.pop("_observed", None)
        state["_renderer"] = state["_render_data"] = state["_camera"] = None
        del state["model"]  # MjData carries its model: the copy then has one model, shared by both
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.model = self.data.model
        self._bind_views()

    # --- the task -------------------------------------------------------------------------------------------

    @property
    def cost_names(self) -> tuple[str, ...]:
        """Names of the cost signals, in the order of ``info["costs"]`` and ``cost_limits``."""
        return COST_NAMES

    @property
    def options(self) -> Mapping[str, Any]:
        """The v4 task options in effect (read-only): the defaults with the caller's overrides."""
        return self.task.options

    def qpos_from_observations(self, observations: np.ndarray) -> np.ndarray:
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
        observations = np.asarray(observations, dtype=np.float64)
        nq = self.model.nq
        if not self.options["exclude_current_positions_from_observation"]:
            return observations[:, :nq].copy()
        excluded = int(self.robot.excluded_positions)
        qpos = np.empty((len(observations), nq))
        qpos[:, excluded:] = observations[:, :nq - excluded]
        root_velocity = observations[:, nq - excluded:nq]  # qvel[:excluded]
        steps = float(self.dt) * 0.5 * (root_velocity[1:] + root_velocity[:-1])
        qpos[:, :excluded] = self.init_qpos[:excluded] + np.concatenate([np.zeros((1, excluded)), np.cumsum(steps, axis=0)])
        return qpos

    def _positions(self) -> np.ndarray:
        return self.task.positions(self._qpos, self._xpos, self._xipos, self._body_mass, self._torso)

    def _observation(self, state: np.ndarray, contact_forces: np.ndarray | None) -> np.ndarray:
        extras = self._observed if contact_forces is None else (*self._observed, contact_forces.reshape(-1))
        return self.task.observation(state, extras)

    def _contact_forces(self) -> np.ndarray | None:
        """Ant-v4's ``contact_forces`` (cfrc_ext clipped to contact_force_range) when it uses them, else None."""
        force_range = self.task.contact_force_range
        return None if force_range is None else np.clip(self._cfrc_ext, *force_range)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        qpos, qvel = sample_initial_state(self.robot, self.options, self.np_random, self.init_qpos, self.init_qvel)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)
        return self._observation(np.concatenate((self._qpos, self._qvel)), self._contact_forces()), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        task = self.task
        action = self._checked_action(action)
        # The planar robots' velocity is qpos[0]'s: read as a scalar, the same numbers as
        # Task.positions / Task.velocities give (the batched env uses those).
        before = self._qpos[0] if self._planar else self._positions()
        self._ctrl[:] = action  # MuJoCo clamps ctrl to ctrlrange; the control cost below does not
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        if task.external_forces:
            mujoco.mj_rnePostConstraint(self.model, self.data)  # as v4's do_simulation
        if self._planar:
            forward_velocity = velocity = (self._qpos[0] - before) / self.dt
        else:
            forward_velocity, velocity = task.velocities(before, self._positions(), self.dt)

        # v4's control_cost, in the action's own dtype (float32 for the action space's samples).
        penalty = task.ctrl_cost_weight * np.add.reduce(np.square(self._ctrl if self.robot.ctrl_cost_on_ctrl else action))
        contact_forces = self._contact_forces()
        if contact_forces is not None:  # Ant-v4's contact_cost
            penalty = penalty + task.contact_cost_weight * np.square(contact_forces).sum()
        reward = task.forward_reward_weight * forward_velocity
        state = np.concatenate((self._qpos, self._qvel))
        terminated = False
        if task.health is not None:
            healthy = task.health.contains(state)
            reward = reward + task.healthy_rewards(healthy)
            terminated = not healthy and task.terminate_when_unhealthy
        reward = float(reward - penalty)

        velocity = float(velocity)
        cost = 1.0 if velocity > self.velocity_threshold else 0.0
        info = {"costs": np.array((cost,)), "cost": cost, "velocity": velocity}
        return self._observation(state, contact_forces), reward, terminated, False, info

    def _checked_action(self, action: Any) -> np.ndarray:
        """``action`` as an array of its own real dtype and shape (nu,), finite; else a one-line ValueError."""
        try:
            array = np.asarray(action)
        except (TypeError, ValueError):  # ragged nested sequences
            array = np.asarray(None)
        if array.dtype.kind not in REAL_KINDS:
            raise ValueError(self._bad_action(action, f"a float array of shape {self._action_shape}, got dtype {array.dtype}"))
        if array.shape != self._action_shape:
            raise ValueError(self._bad_action(action, f"shape {self._action_shape}, got shape {array.shape}"))
        # One reduction in the common case: a finite sum means finite entries (a sum can overflow,
        # so a non-finite one is checked entry by entry).
        if array.dtype.kind == "f" and not math.isfinite(np.add.reduce(array, axis=None)) and not np.isfinite(array).all():
            raise ValueError(self._bad_action(action, "finite values (no NaN or inf)"))
        return array

    def _bad_action(self, action: Any, expected: str) -> str:
        return f"action {one_line_repr(action)} is not in the action space {self.action_space}: expected {expected}"

    def set_state(self, qpos: Sequence[float], qvel: Sequence[float]) -> None:
        """Set the joint positions and velocities and run mj_forward, as v4's ``set_state``."""
        qpos = finite_state_array("qpos", qpos, (self.model.nq,))
        qvel = finite_state_array("qvel", qvel, (self.model.nv,))  # both checked before either is written
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    # --- rendering --------------------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """An RGB frame (height, width, 3) uint8 when render_mode="rgb_array", from a camera tracking the robot."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() was called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self._render_data = mujoco.MjData(self.model)
            self._camera = tracking_camera(self.robot, self.model)
        assert self._render_data is not None and self._camera is not None
        # The frame is computed on a scratch copy: mj_forward on self.data would refresh the body
        # positions the next step's velocity reads, and v4 reads them stale.
        mujoco.mj_copyData(self._render_data, self.model, self.data)
        mujoco.mj_forward(self.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = self._render_data = None


def sample_initial_state(robot: Robot, options: Mapping[str, Any], rng: np.random.Generator,
                         init_qpos: np.ndarray, init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """v4's ``reset_model`` draws, in its order: qpos noise, then qvel noise, from ``rng``."""
    scale = options["reset_noise_scale"]
    qpos = init_qpos + rng.uniform(low=-scale, high=scale, size=init_qpos.size)
    if robot.qvel_noise == "normal":
        qvel = init_qvel + scale * rng.standard_normal(init_qvel.size)
    else:
        qvel = init_qvel + rng.uniform(low=-scale, high=scale, size=init_qvel.size)
    return qpos, qvel


def tracking_camera(robot: Robot, model: mujoco.MjModel) -> mujoco.MjvCamera:
    """A camera that follows the torso, at v4's ``DEFAULT_CAMERA_CONFIG`` distance and elevation."""
    camera = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, camera)
    module = importlib.import_module(robot.reference.split(":")[0])
    for key, value in getattr(module, "DEFAULT_CAMERA_CONFIG", {}).items():
        if isinstance(value, np.ndarray):
            getattr(camera, key)[:] = value
        else:
            setattr(camera, key, value)
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    if camera.trackbodyid <= 0:
        camera.trackbodyid = 1  # the torso
    return camera
