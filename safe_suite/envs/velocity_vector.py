"""Batched velocity tasks: one MuJoCo model of a robot, N states, stepped in C by ``mujoco.batch.Batch``.

``gymnasium.make_vec("SafeHopperVelocity-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds it. Its results are identical to ``SyncVectorEnv`` of N single envs seeded ``seed, seed+1, ...``
(each sub-env keeps its own generator, drawn in a single env's order), with the autoreset modes
and the ``info`` layout of ``safe_suite.envs.vector.SafeVectorEnv``. The task (observation,
health, velocity) is computed by the same ``velocity.Task`` methods as the single env, on (N, ...)
arrays.

Reading positions as v4 reads them: the velocity's "before" is the positions the previous step
left (after ``Batch.step``, bound body positions are those of the last substep's last evaluation,
as MjData's are after ``mj_step``: tested bit for bit) or those of the reset state after
``mj_forward``. Humanoid (and Ant
with ``use_contact_forces``) also observe cfrc_ext, which v4 computes with ``mj_rnePostConstraint``
after the frame-skip simulation; ``Batch.step`` does not run it, so that batch is persistent (one
MjData per simulation, about 0.2 MB each) and each simulation's MjData is fetched to run it.
"""

from __future__ import annotations

import math
import os
from typing import Any, Mapping, Sequence

import mujoco
import mujoco.batch
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from safe_suite.envs.base import REAL_KINDS, finite_state_array, one_line_repr, validate_cost_limits
from safe_suite.envs.velocity import (
    COST_NAMES,
    DEFAULT_COST_LIMITS,
    Task,
    load_model,
    resolve_options,
    robot_named,
    sample_initial_state,
    validate_velocity_threshold,
)


class SafeVelocityVectorEnv(VectorEnv):
    """N copies of one velocity task, batched in C.

    ``step`` returns ``(obs (N, d), rewards (N,), terminations (N,), truncations (N,), info)`` with
    ``info["costs"]`` float64 (N, 1), ``info["cost"]`` (N,) and ``info["velocity"]`` (N,), the
    measured velocity (m/s).

    Autoreset (``metadata["autoreset_mode"]``), as ``SafeVectorEnv``:

    * ``NEXT_STEP`` (default): the step after an episode ends resets that sub-env, ignores its
      action and returns its first observation with reward, cost and velocity 0 and
      ``terminated = truncated = False``.
    * ``SAME_STEP``: the step that ends an episode returns the next episode's first observation;
      the ended episode's last one is in ``info["final_obs"]`` (N, d), valid where
      ``info["_final_obs"]`` (N,) is True. ``info["costs"]`` and ``info["velocity"]`` still hold
      the values of the step that ended the episode.

    Truncation follows Gymnasium's ``TimeLimit``: True once an episode has run ``max_episode_steps``.
    """

    def __init__(
        self,
        num_envs: int,
        robot: str = "hopper",
        velocity_threshold: float | None = None,
        cost_limits: Sequence[float] | None = None,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        nthread: int | None = None,
        **options: Any,
    ) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid; expected an integer >= 1")
        if max_episode_steps is None or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps!r} is invalid; expected an integer >= 1")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(
                f"autoreset_mode={autoreset_mode!r} is not supported; expected AutoresetMode.NEXT_STEP "
                "or AutoresetMode.SAME_STEP"
            )
        self.robot = robot_named(robot)
        options = resolve_options(self.robot, options)
        self.num_envs = int(num_envs)
        self.velocity_threshold = validate_velocity_threshold(velocity_threshold, self.robot)
        self.cost_names = COST_NAMES
        self.cost_limits = validate_cost_limits(cost_limits, COST_NAMES, DEFAULT_COST_LIMITS)
        self.max_episode_steps = int(max_episode_steps)
        self.autoreset_mode = autoreset_mode
        self.render_mode = None

        self.model = load_model(self.robot, options)
        self.task = Task.of(self.robot, options, self.model.nq, self.model.nv)
        self.frame_skip = self.robot.frame_skip
        self.dt = self.model.opt.timestep * self.frame_skip
        self.metadata = {"render_modes": [], "render_fps": int(np.round(1.0 / self.dt)), "autoreset_mode": autoreset_mode}
        low, high = self.model.actuator_ctrlrange.copy().astype(np.float32).T
        self.single_action_space = spaces.Box(low=low, high=high, dtype=np.float32)
        size = self.task.observation_size(self.model)
        self.single_observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(size,), dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._action_shape = (self.num_envs, self.model.nu)

        self.nthread = min(os.cpu_count() or 1, self.num_envs) if nthread is None else int(nthread)
        self._body_mass = self.model.body_mass.copy()
        self._torso = self.model.body("torso").id
        # Body kinematics are needed after a reset for the velocity's "before" (Ant, Humanoid) and
        # for observed com-based fields (Humanoid); the planar robots observe qpos and qvel alone.
        self._needs_forward = self.robot.velocity_rule != "forward_x" or bool(self.robot.observed_fields)
        self._init_qpos = self.model.qpos0.copy()
        self._init_qvel = np.zeros(self.model.nv)
        self._cfrc_ext = np.zeros((self.num_envs, self.model.nbody, 6)) if self.task.external_forces else None
        self._has_extras = bool(self.robot.observed_fields) or self.task.contact_force_range is not None
        self._scratch = mujoco.MjData(self.model) if self.task.external_forces else None
        self._make_batch()
        self._positions = np.zeros((self.num_envs, 1 if self.robot.velocity_rule == "forward_x" else 2))
        # Episode lengths without a per-step array update: sub-env i's episode started at step
        # _episode_start[i] of this env's step count, so it has run _step_count - _episode_start[i] steps.
        self._step_count = 0
        self._episode_start = np.zeros(self.num_envs, dtype=np.int64)
        self._ctrl_cost_weights: dict[np.dtype, np.generic] = {}
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._rngs: list[np.random.Generator] | None = None

    @property
    def options(self) -> Mapping[str, Any]:
        """The v4 task options in effect (read-only): the defaults with the caller's overrides."""
        return self.task.options

    def _make_batch(self, state: np.ndarray | None = None) -> None:
        """The batch and its bound views; ``state`` (the batch's state rows) restores a copy."""
        self._batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=self.nthread,
                                         persistent=self.task.external_forces)
        # A simulation is its state row (a call loads it, steps, saves it back), so writing the
        # row mj_resetData leaves resets a sub-env: cheaper than Batch.reset, which in a
        # persistent batch also clears that simulation's whole MjData.
        self._batch.reset(np.zeros(1, dtype=np.int32), stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._reset_row = self._batch.state[0].copy()
        if state is not None:
            self._batch.state[:] = state
        self._qpos = self._batch.bind("qpos")
        self._qvel = self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        # The state rows hold qvel right after qpos (mjtState's order): (qpos, qvel) is one view.
        start = (self._qpos.ctypes.data - self._batch.state.ctypes.data) // self._batch.state.itemsize
        self._state_vector = self._batch.state[:, start:start + self.model.nq + self.model.nv]
        assert np.shares_memory(self._state_vector[:, self.model.nq:], self._qvel[:, :1])
        # Outputs are copied out after every call: bind only what the task reads.
        self._xpos = self._batch.bind("xpos") if self.robot.velocity_rule == "torso_xy" else None
        self._xipos = self._batch.bind("xipos") if self.robot.velocity_rule == "mass_center_xy" else None
        self._observed = [self._batch.bind(name).reshape(self.num_envs, -1)
                          for name in self.robot.observed_fields if name != "cfrc_ext"]

    # --- copying: the batch is rebuilt from its state rows -----------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for name in ("_batch", "_qpos", "_qvel", "_ctrl", "_state_vector", "_xpos", "_xipos", "_observed", "_scratch",
                     "_reset_row"):
            del state[name]
        state["_batch_state"] = self._batch.state.copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        batch_state = state.pop("_batch_state")
        self.__dict__.update(state)
        self._scratch = mujoco.MjData(self.model) if self.task.external_forces else None
        self._make_batch(batch_state)

    # --- the task --------------------------------------------------------------------------------------------

    def _extras(self, ids: np.ndarray | slice) -> list[np.ndarray]:
        """The observed fields beyond qpos and qvel of sub-envs ``ids``, flattened, (n, k) each, in
        v4's order (cfrc_ext is the last of Humanoid's, and Ant's contact forces come last)."""
        extras = [field[ids] for field in self._observed]
        if self._cfrc_ext is not None:
            forces = self._cfrc_ext[ids]
            if "cfrc_ext" in self.robot.observed_fields:
                extras.append(forces.reshape(forces.shape[0], -1))
            if self.task.contact_force_range is not None:
                extras.append(np.clip(forces, *self.task.contact_force_range).reshape(forces.shape[0], -1))
        return extras

    def _observations(self, ids: np.ndarray | slice = slice(None)) -> np.ndarray:
        return self.task.observation(self._state_vector[ids], self._extras(ids) if self._has_extras else ())

    def _positions_of(self, ids: np.ndarray | slice) -> np.ndarray:
        xpos = None if self._xpos is None else self._xpos[ids]
        xipos = None if self._xipos is None else self._xipos[ids]
        return self.task.positions(self._qpos[ids], xpos, xipos, self._body_mass, self._torso)

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env; an int seed gives sub-env i the seed ``seed + i``."""
        if seed is None:
            seeds: Sequence[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds; expected one per sub-env ({self.num_envs})")
        if seed is not None or self._rngs is None:
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._reset_sub_envs(np.arange(self.num_envs))
        self._needs_reset[:] = False
        return self._observations(), {}

    def _reset_sub_envs(self, ids: np.ndarray) -> None:
        """v4's reset for sub-envs ``ids``: mj_resetData, noise from each one's generator, mj_forward."""
        assert self._rngs is not None
        self._batch.state[ids] = self._reset_row
        for i in ids.tolist():
            self._qpos[i], self._qvel[i] = sample_initial_state(
                self.robot, self.options, self._rngs[i], self._init_qpos, self._init_qvel
            )
        if self._needs_forward:
            self._batch.forward(ids)
        if self._cfrc_ext is not None:
            self._cfrc_ext[ids] = 0.0  # mj_resetData zeroes it and mj_forward does not compute it
        self._positions[ids] = self._positions_of(ids)
        self._episode_start[ids] = self._step_count

    def _checked_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as an array of its own real dtype and shape (N, nu), finite; else a one-line ValueError."""
        try:
            array = np.asarray(actions)
        except (TypeError, ValueError):  # ragged nested sequences
            array = np.asarray(None)
        if array.dtype.kind not in REAL_KINDS:
            raise ValueError(self._bad_actions(actions, f"a float array of shape {self._action_shape}, got dtype {array.dtype}"))
        if array.shape != self._action_shape:
            raise ValueError(self._bad_actions(actions, f"a float array of shape {self._action_shape}, got shape {array.shape}"))
        # One reduction in the common case: a finite sum means finite entries (a sum can overflow,
        # so a non-finite one is checked entry by entry).
        if array.dtype.kind == "f" and not math.isfinite(np.add.reduce(array, axis=None)) and not np.isfinite(array).all():
            raise ValueError(self._bad_actions(actions, "finite values (no NaN or inf)"))
        return array

    def _ctrl_cost_weight(self, dtype: np.dtype) -> np.generic:
        """ctrl_cost_weight as a scalar of the dtype that ``weight * sums`` has (NEP 50: the Python
        float takes a float array's dtype, float64 for integers): the same numbers, without the
        Python-scalar conversion on every step."""
        result = (self.task.ctrl_cost_weight * np.zeros(1, dtype)).dtype
        weight = self._ctrl_cost_weights[dtype] = result.type(self.task.ctrl_cost_weight)
        return weight

    def _bad_actions(self, actions: Any, expected: str) -> str:
        return f"actions {one_line_repr(actions)} are not in the action space {self.action_space}: expected {expected}"

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._rngs is None:
            raise RuntimeError("step() was called before reset(); call reset() first")
        task = self.task
        actions = self._checked_actions(actions)
        before = self._positions
        self._ctrl[:] = actions  # MuJoCo clamps ctrl to ctrlrange; the control cost below does not
        self._batch.step(nstep=self.frame_skip)
        if self._cfrc_ext is not None:
            self._external_contact_forces()
        self._positions = after = self._positions_of(slice(None))
        forward_velocity, velocity = task.velocities(before, after, self.dt)

        # v4's control cost, in the actions' own dtype (Humanoid: of ctrl, float64).
        sums = np.add.reduce(np.square(self._ctrl if self.robot.ctrl_cost_on_ctrl else actions), axis=1)
        weight = self._ctrl_cost_weights.get(sums.dtype)
        penalty = (self._ctrl_cost_weight(sums.dtype) if weight is None else weight) * sums
        if task.contact_force_range is not None:  # Ant-v4's contact_cost
            forces = np.clip(self._cfrc_ext, *task.contact_force_range)
            penalty = penalty + task.contact_cost_weight * np.add.reduce(np.square(forces), axis=(1, 2))
        # The weight multiplies unless it is 1 (the same numbers); a new array, not a view of velocity.
        rewards = forward_velocity * task.forward_reward_weight
        if task.health is None:
            terminated = np.zeros(self.num_envs, dtype=bool)
        else:
            healthy = task.health.contains(self._state_vector)
            rewards += task.healthy_rewards(healthy)
            terminated = ~healthy if task.terminate_when_unhealthy else np.zeros(self.num_envs, dtype=bool)
        rewards -= penalty
        self._step_count += 1
        truncated = self._episode_start <= self._step_count - self.max_episode_steps
        obs = self._observations()
        costs = (velocity > self.velocity_threshold).astype(np.float64)
        info: dict[str, Any] = {}

        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            if np.logical_or.reduce(self._needs_reset):
                # These sub-envs ended last step: this step resets them and ignores their action.
                restarting = np.flatnonzero(self._needs_reset)
                self._reset_sub_envs(restarting)
                obs[restarting] = self._observations(restarting)
                rewards[restarting] = 0.0
                terminated[restarting] = False
                truncated[restarting] = False
                costs[restarting] = 0.0
                velocity[restarting] = 0.0
            self._needs_reset = terminated | truncated
        else:
            ended = terminated | truncated
            info["_final_obs"] = ended
            if np.logical_or.reduce(ended):
                info["final_obs"] = obs.copy()
                ending = np.flatnonzero(ended)
                self._reset_sub_envs(ending)
                obs[ending] = self._observations(ending)

        info["costs"] = costs[:, None]
        info["cost"] = costs  # the same numbers as info["costs"][:, 0] (one cost)
        info["velocity"] = velocity
        return obs, rewards, terminated, truncated, info

    def _external_contact_forces(self) -> None:
        """cfrc_ext of every simulation, as v4's mj_rnePostConstraint after mj_step computes it."""
        assert self._cfrc_ext is not None and self._scratch is not None
        get_data, rne, model, scratch = self._batch.get_data, mujoco.mj_rnePostConstraint, self.model, self._scratch
        for i in range(self.num_envs):
            get_data(i, scratch)  # the simulation's MjData as its last step left it (persistent batch)
            rne(model, scratch)
            self._cfrc_ext[i] = scratch.cfrc_ext

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Set every sub-env's joint positions (N, nq) and velocities (N, nv), then mj_forward, as v4's set_state."""
        qpos = finite_state_array("qpos", qpos, self._qpos.shape)
        qvel = finite_state_array("qvel", qvel, self._qvel.shape)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        self._batch.forward()
        self._positions = self._positions_of(slice(None))

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of every sub-env's joint positions (N, nq) and velocities (N, nv)."""
        return self._qpos.copy(), self._qvel.copy()

    def close_extras(self, **kwargs: Any) -> None:
        self._batch = None  # type: ignore[assignment]


def make_velocity_vector(num_envs: int, **kwargs: Any) -> SafeVelocityVectorEnv:
    """Vector entry point of the six velocity ids (the registration passes ``robot=``)."""
    return SafeVelocityVectorEnv(num_envs, **kwargs)
