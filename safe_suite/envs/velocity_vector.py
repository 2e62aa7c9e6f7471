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
``mj_forward``.

Humanoid (and Ant with ``use_contact_forces``) also observe cfrc_ext, which v4 computes with
``mj_rnePostConstraint`` after the frame-skip simulation, from the last substep's contacts and
constraint forces. ``Batch.step`` neither runs it nor keeps those fields, so for these robots the
batch (on its threads) runs the first ``frame_skip - 1`` substeps and the last one runs on scratch
MjData, once per simulation: ``mj_setState`` of the simulation's state row (mjSTATE_INTEGRATION, the
whole state a step starts from, so the step is the batch's own, bit for bit), ``mj_step``,
``mj_rnePostConstraint``, ``mj_getState`` back into the row, and the fields the task reads copied
out (about 400 numbers). With ``nthread`` > 1 the simulations are split among that many Python
threads, one scratch MjData each (``mj_step`` releases the GIL); with one thread, the whole
simulation runs on the scratch MjData, as a one-thread batch would run it on one MjData. A
persistent batch would instead keep one MjData per simulation and fetch the whole of it (0.55 MB
for Humanoid) after every step.

The step is written for small N, where numpy's cost per call (0.3-1 us), not the arithmetic, is
what counts: constants are 0-d arrays of the right dtype (a Python float operand is converted on
every call), the sum of squared actions doubles as the finiteness check, an observation is one
np.maximum and one np.minimum (Hopper, Walker2d) or one copy, and the episode bookkeeping (can any
sub-env be truncated, did any end) is Python integers and one ``np.count_nonzero`` rather than
array reductions.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Mapping, Sequence

import mujoco
import mujoco.batch
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from safe_suite.envs.base import REAL_KINDS, finite_state_array, one_line_repr, validate_cost_limits
from safe_suite.envs.vector import check_vector_arguments, sub_env_generators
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

_FIRST = np.zeros(1, dtype=np.int64)  # the sub-env ids of a batch of one (never written)


class SafeVelocityVectorEnv(VectorEnv):
    """N copies of one velocity task, batched in C.

    ``step`` returns ``(obs (N, d), rewards (N,), terminations (N,), truncations (N,), info)`` with
    ``info["costs"]`` float64 (N, 1), ``info["cost"]`` (N,) and ``info["velocity"]`` (N,), the
    measured velocity (m/s). Every returned array is new on every step.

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
        autoreset_mode = check_vector_arguments(num_envs, max_episode_steps, autoreset_mode)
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
        self.task = task = Task.of(self.robot, options, self.model.nq, self.model.nv)
        self.frame_skip = self.robot.frame_skip
        self.dt = self.model.opt.timestep * self.frame_skip
        self.metadata = {"render_modes": [], "render_fps": int(np.round(1.0 / self.dt)), "autoreset_mode": autoreset_mode}
        low, high = self.model.actuator_ctrlrange.copy().astype(np.float32).T
        self.single_action_space = spaces.Box(low=low, high=high, dtype=np.float32)
        size = task.observation_size(self.model)
        self.single_observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(size,), dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._action_shape = (self.num_envs, self.model.nu)

        self.nthread = min(os.cpu_count() or 1, self.num_envs) if nthread is None else int(nthread)
        self._body_mass = self.model.body_mass.copy()
        self._total_mass = float(self._body_mass.sum())  # the same number Task.positions would sum each time
        self._torso = self.model.body("torso").id
        self._planar = self.robot.velocity_rule == "forward_x"
        # Body kinematics are needed after a reset for the velocity's "before" (Ant, Humanoid) and
        # for observed com-based fields (Humanoid); the planar robots observe qpos and qvel alone.
        self._needs_forward = not self._planar or bool(self.robot.observed_fields)
        self._init_qpos = self.model.qpos0.copy()
        self._init_qvel = np.zeros(self.model.nv)
        # The fields beyond qpos and qvel that the task reads come, for the robots that need
        # cfrc_ext, from the scratch MjData (module docstring); only such robots observe any.
        assert task.external_forces or not self.robot.observed_fields
        self._observed_fields = tuple(name for name in self.robot.observed_fields if name != "cfrc_ext")
        self._observes_cfrc_ext = "cfrc_ext" in self.robot.observed_fields
        assert not self._observes_cfrc_ext or self.robot.observed_fields[-1] == "cfrc_ext"  # v4's order, below
        self._extras: np.ndarray | None = None
        """(N, k): Humanoid's observed fields but cfrc_ext (cinert, cvel, qfrc_actuator), flattened, in v4's order."""
        self._cfrc_ext: np.ndarray | None = None
        """(N, nbody, 6): cfrc_ext as mj_rnePostConstraint left it after each sub-env's last step."""
        self._body_positions: np.ndarray | None = None
        """(N, nbody, 3): xpos (Ant) or xipos (Humanoid), bound to the batch or copied from the scratch MjData."""
        if task.external_forces:
            data = mujoco.MjData(self.model)
            self._extras = np.zeros((self.num_envs, sum(getattr(data, name).size for name in self._observed_fields)))
            self._cfrc_ext = np.zeros((self.num_envs, self.model.nbody, 6))
            if not self._planar:
                self._body_positions = np.zeros((self.num_envs, self.model.nbody, 3))
            self._bind_scratch()
        self._make_batch()
        self._before = np.zeros(self.num_envs if self._planar else (self.num_envs, 2))
        """The positions the next step's velocity starts from: qpos[:, 0] (planar robots) or (N, 2)."""

        # Constants of step as 0-d arrays: a ufunc converts a Python float operand on every call.
        self._dt = np.array(self.dt)
        self._threshold = np.array(self.velocity_threshold)
        weight = task.forward_reward_weight
        self._forward_reward_weight = None if weight == 1.0 else np.array(weight)  # x * 1.0 is x, bit for bit
        self._terminates = task.health is not None and task.terminate_when_unhealthy
        self._healthy_reward = np.array(task.healthy_reward)  # paid every step when unhealthy states terminate
        self._ctrl_cost_weights: dict[np.dtype, np.ndarray] = {}

        # Episode lengths without a per-step array update: sub-env i's episode started at step
        # _episode_start[i] of this env's step count, so it has run _step_count - _episode_start[i]
        # steps; no sub-env can be truncated before step _truncation_step.
        self._step_count = 0
        self._episode_start = np.zeros(self.num_envs, dtype=np.int64)
        self._truncation_step = self.max_episode_steps
        self._restarting: np.ndarray | None = None
        """NEXT_STEP: the sub-envs that ended last step, which this step resets; None when none did."""
        self._rngs: list[np.random.Generator] | None = None

    @property
    def options(self) -> Mapping[str, Any]:
        """The v4 task options in effect (read-only): the defaults with the caller's overrides."""
        return self.task.options

    def _make_batch(self, state: np.ndarray | None = None) -> None:
        """The batch and its bound views; ``state`` (the batch's state rows) restores a copy."""
        self._batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=self.nthread)
        # A simulation is its state row (a call loads it, steps, saves it back), so writing the
        # row mj_resetData leaves resets a sub-env.
        self._batch.reset(np.zeros(1, dtype=np.int32), stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._reset_row = self._batch.state[0].copy()
        if state is not None:
            self._batch.state[:] = state
        self._qpos = self._batch.bind("qpos")
        self._qvel = self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        self._x = self._qpos[:, 0]  # the planar robots' position, a live view
        # The state rows hold qvel right after qpos (mjtState's order): (qpos, qvel) is one view.
        start = (self._qpos.ctypes.data - self._batch.state.ctypes.data) // self._batch.state.itemsize
        self._state_vector = self._batch.state[:, start:start + self.model.nq + self.model.nv]
        assert np.shares_memory(self._state_vector[:, self.model.nq:], self._qvel[:, :1])
        self._observed_state = self._state_vector[:, self.task.position_start:]  # the observed part, a live view
        # Humanoid's observation is one concatenation of views made once (Task.observation's pieces).
        self._observation_parts: tuple[np.ndarray, ...] | None = None
        if self._extras is not None and self._observes_cfrc_ext and self.task.contact_force_range is None:
            assert self._cfrc_ext is not None
            self._observation_parts = (self._observed_state, *((self._extras,) if self._observed_fields else ()),
                                       self._cfrc_ext.reshape(self.num_envs, -1))
        if not self._planar and not self.task.external_forces:
            # Outputs are copied out after every call: bind only what the task reads.
            self._body_positions = self._batch.bind("xpos" if self.robot.velocity_rule == "torso_xy" else "xipos")

    def _bind_scratch(self) -> None:
        """The scratch MjData of the robots that need cfrc_ext, one per thread of the last substep."""
        assert self._extras is not None and self._cfrc_ext is not None
        threads = max(1, min(self.nthread, self.num_envs))
        self._scratches = [_Scratch(self) for _ in range(threads)]
        # Thread t runs sub-envs _chunks[t]: contiguous, as even as can be.
        bounds = np.linspace(0, self.num_envs, threads + 1).round().astype(int).tolist()
        self._chunks = list(zip(bounds[:-1], bounds[1:]))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = -1

    # --- copying: the batch is rebuilt from its state rows -----------------------------------------------

    _BOUND = ("_batch", "_qpos", "_qvel", "_ctrl", "_x", "_state_vector", "_observed_state", "_observation_parts",
              "_reset_row")
    _SCRATCH = ("_scratches", "_chunks", "_pool", "_pool_pid")

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for name in self._BOUND + (self._SCRATCH if self.task.external_forces else ("_body_positions",)):
            state.pop(name, None)
        state["_batch_state"] = self._batch.state.copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        batch_state = state.pop("_batch_state")
        self.__dict__.update(state)
        if self.task.external_forces:
            self._bind_scratch()
        else:
            self._body_positions = None
        self._make_batch(batch_state)

    # --- the task --------------------------------------------------------------------------------------------

    def _observations(self, ids: np.ndarray | slice | None = None) -> np.ndarray:
        """v4's observation (Task.observation) of sub-envs ``ids`` (None: all): qpos, qvel, then the
        extras (Humanoid's observed fields; Ant's contact forces, cfrc_ext clipped to
        contact_force_range, when it uses them)."""
        if ids is None:
            if self._extras is None:  # Task.observation's copy or clip, on the view made once
                clip = self.task.observation_clip
                return self._observed_state.copy() if clip is None else clip.apply(self._observed_state)
            if self._observation_parts is not None:
                return np.concatenate(self._observation_parts, axis=1)
            ids = slice(None)
        extras: tuple[np.ndarray, ...] = ()
        if self._extras is not None:
            assert self._cfrc_ext is not None
            forces = self._cfrc_ext[ids]
            extras = (self._extras[ids],) if self._observed_fields else ()
            if self._observes_cfrc_ext:  # after the other observed fields (v4's order)
                extras += (forces.reshape(forces.shape[0], -1),)
            if self.task.contact_force_range is not None:
                forces = np.clip(forces, *self.task.contact_force_range)
                extras += (forces.reshape(forces.shape[0], -1),)
        return self.task.observation(self._state_vector[ids], extras)

    def _positions_of(self, ids: np.ndarray | slice | int) -> np.ndarray:
        """The positions the velocity is the difference of: qpos[:, 0] (n,), or (n, 2) (Task.positions);
        for an int id, of that sub-env alone."""
        if self._planar:
            return self._x[ids].copy()
        assert self._body_positions is not None
        bodies = self._body_positions[ids]
        return self.task.positions(self._qpos[ids], bodies, bodies, self._body_mass, self._torso, self._total_mass)

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env; an int seed gives sub-env i the seed ``seed + i``."""
        self._rngs = sub_env_generators(seed, self.num_envs, self._rngs)
        self._reset_sub_envs(np.arange(self.num_envs))
        self._restarting = None
        return self._observations(), {}

    def _reset_sub_envs(self, ids: np.ndarray) -> None:
        """v4's reset for sub-envs ``ids``: mj_resetData, noise from each one's generator, mj_forward."""
        assert self._rngs is not None
        self._batch.state[ids] = self._reset_row
        for i in ids.tolist():
            self._qpos[i], self._qvel[i] = sample_initial_state(
                self.robot, self.options, self._rngs[i], self._init_qpos, self._init_qvel
            )
        if self.task.external_forces:
            self._forward_on_scratch(ids)
            self._cfrc_ext[ids] = 0.0  # mj_resetData zeroes it and mj_forward does not compute it
        elif self._needs_forward:
            self._batch.forward(ids)
        self._before[ids] = self._positions_of(ids)
        self._episode_start[ids] = self._step_count
        self._truncation_step = int(self._episode_start.min()) + self.max_episode_steps

    def _checked_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as an array of its own real dtype and shape (N, nu); else a one-line ValueError.
        Finiteness is checked in ``step``, on the sums of squares it computes anyway."""
        try:
            array = np.asarray(actions)
        except (TypeError, ValueError):  # ragged nested sequences
            array = np.asarray(None)
        if array.dtype.kind not in REAL_KINDS:
            raise ValueError(self._bad_actions(actions, f"a float array of shape {self._action_shape}, got dtype {array.dtype}"))
        if array.shape != self._action_shape:
            raise ValueError(self._bad_actions(actions, f"a float array of shape {self._action_shape}, got shape {array.shape}"))
        return array

    def _ctrl_cost_weight(self, dtype: np.dtype) -> np.ndarray:
        """ctrl_cost_weight as a 0-d array of the dtype that ``weight * sums`` has (NEP 50: the
        Python float takes a float array's dtype, float64 for integers): the same numbers, without
        the Python-scalar conversion on every step."""
        result = (self.task.ctrl_cost_weight * np.zeros(1, dtype)).dtype
        weight = self._ctrl_cost_weights[dtype] = np.array(self.task.ctrl_cost_weight, dtype=result)
        return weight

    def _bad_actions(self, actions: Any, expected: str) -> str:
        return f"actions {one_line_repr(actions)} are not in the action space {self.action_space}: expected {expected}"

    def _control_costs(self, actions: np.ndarray, axis: int | None) -> np.ndarray:
        """v4's control cost ``ctrl_cost_weight * sum(square(action))`` per sub-env (``axis=1``, (N,))
        or of all actions (``axis=None``, a numpy scalar; with one sub-env, its cost: the same
        contiguous reduction as the single env's), in the actions' own dtype (Humanoid: of
        ctrl, float64). Computed before the step, it is also the finiteness check: a finite sum of
        squares means finite actions (a square can overflow, so a non-finite sum is checked entry
        by entry)."""
        squares = np.square(actions.astype(np.float64) if self.robot.ctrl_cost_on_ctrl else actions)  # ctrl's cast
        sums = np.add.reduce(squares, axis=axis)
        if actions.dtype.kind == "f" and not math.isfinite(sums if axis is None else np.add.reduce(sums)):
            if not np.isfinite(actions).all():
                raise ValueError(self._bad_actions(actions, "finite values (no NaN or inf)"))
        weight = self._ctrl_cost_weights.get(sums.dtype)
        if weight is None:
            weight = self._ctrl_cost_weight(sums.dtype)
        return weight * sums if axis is not None else weight[()] * sums  # a scalar's product: numpy's scalar math

    def _simulate(self, actions: np.ndarray) -> None:
        self._ctrl[:] = actions  # MuJoCo clamps ctrl to ctrlrange; the control cost does not
        if self.task.external_forces:
            self._simulate_with_contact_forces()
        else:
            self._batch.step(nstep=self.frame_skip)

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._rngs is None:
            raise RuntimeError("step() was called before reset(); call reset() first")
        actions = self._checked_actions(actions)
        if self.num_envs == 1:
            return self._step_one(actions)
        task, num_envs = self.task, self.num_envs
        penalty = self._control_costs(actions, axis=1)
        self._simulate(actions)
        if self._planar:
            # The single env's (qpos[0] after - qpos[0] before) / dt, on (N,) arrays.
            forward_velocity = velocity = (self._x - self._before) / self._dt
            self._before = self._x.copy()
        else:
            after = self._positions_of(slice(None))
            forward_velocity, velocity = task.velocities(self._before, after, self.dt)
            self._before = after
        if task.contact_force_range is not None:  # Ant-v4's contact_cost
            forces = np.clip(self._cfrc_ext, *task.contact_force_range)
            penalty = penalty + task.contact_cost_weight * np.add.reduce(np.square(forces), axis=(1, 2))

        # The single env's order: weight x forward velocity, + healthy reward, - penalty; each a
        # new array, never a view of velocity (returned in info).
        weight = self._forward_reward_weight
        rewards = forward_velocity if weight is None else forward_velocity * weight
        if task.health is None:
            rewards = rewards - penalty
            terminated = np.zeros(num_envs, dtype=bool)
        else:
            healthy = task.health.contains(self._state_vector)
            rewards = rewards + (self._healthy_reward if self._terminates else task.healthy_rewards(healthy))
            rewards -= penalty
            terminated = ~healthy if self._terminates else np.zeros(num_envs, dtype=bool)
        self._step_count += 1
        may_truncate = self._step_count >= self._truncation_step
        if may_truncate:
            truncated = self._episode_start <= self._step_count - self.max_episode_steps
        else:
            truncated = np.zeros(num_envs, dtype=bool)
        obs = self._observations()
        costs = np.greater(velocity, self._threshold).astype(np.float64)
        info: dict[str, Any] = {}

        may_end = self._terminates or may_truncate
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            restarting = self._restarting
            if restarting is not None:
                # These sub-envs ended last step: this step resets them and ignores their action.
                self._reset_sub_envs(restarting)
                obs[restarting] = self._observations(restarting)
                rewards[restarting] = 0.0
                terminated[restarting] = False
                truncated[restarting] = False
                costs[restarting] = 0.0
                velocity[restarting] = 0.0
            self._restarting = None
            if may_end:
                ended = terminated | truncated if may_truncate else terminated
                if np.count_nonzero(ended):
                    self._restarting = np.flatnonzero(ended)  # new indices: no view of terminated
        else:
            ended = terminated | truncated if may_end else np.zeros(num_envs, dtype=bool)
            info["_final_obs"] = ended
            if may_end and np.count_nonzero(ended):
                info["final_obs"] = obs.copy()
                ending = np.flatnonzero(ended)
                self._reset_sub_envs(ending)
                obs[ending] = self._observations(ending)

        info["costs"] = costs[:, None]
        info["cost"] = costs  # the same numbers as info["costs"][:, 0] (one cost)
        info["velocity"] = velocity
        return obs, rewards, terminated, truncated, info

    def _step_one(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """``step`` of a batch of one: the single env's arithmetic, on Python floats and numpy
        scalars (the same IEEE operations in the same order, so the same numbers as the array path
        and SafeVelocityEnv), with numpy arrays only where there are arrays (control cost,
        observation, the returned arrays). With one sub-env, the cost of a numpy call (about 1 us
        once MuJoCo's step has pushed numpy out of the caches), not its arithmetic, is the overhead."""
        task = self.task
        penalty = float(self._control_costs(actions, axis=None))  # (1, nu): the sum of its one row
        self._simulate(actions)
        if self._planar:
            x = self._x.item()
            forward_velocity = velocity = (x - self._before.item()) / self.dt
            self._before[0] = x
        else:
            after = self._positions_of(0)
            forward, speed = task.velocities(self._before[0], after, self.dt)
            forward_velocity, velocity = float(forward), float(speed)
            self._before[0] = after
        if task.contact_force_range is not None:  # Ant-v4's contact_cost
            forces = np.clip(self._cfrc_ext[0], *task.contact_force_range)
            penalty = penalty + task.contact_cost_weight * float(np.square(forces).sum())

        reward = forward_velocity if self._forward_reward_weight is None else forward_velocity * task.forward_reward_weight
        terminated = False
        if task.health is not None:
            healthy = task.health.contains_values(self._state_vector[0].tolist())
            reward = reward + task.healthy_rewards(healthy)
            terminated = self._terminates and not healthy
        reward = reward - penalty
        self._step_count += 1
        truncated = self._step_count >= self._truncation_step  # with one sub-env: its episode start + the limit
        obs = self._observations()
        cost = 1.0 if velocity > self.velocity_threshold else 0.0
        info: dict[str, Any] = {}

        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            if self._restarting is not None:
                # The episode ended last step: this step resets it and ignores the action.
                self._reset_sub_envs(self._restarting)
                obs = self._observations()
                reward = cost = velocity = 0.0
                terminated = truncated = False
            self._restarting = _FIRST if terminated or truncated else None
        else:
            ended = terminated or truncated
            info["_final_obs"] = np.array([ended])
            if ended:
                info["final_obs"] = obs
                self._reset_sub_envs(_FIRST)
                obs = self._observations()

        costs = np.array([cost])
        info["costs"] = costs[:, None]
        info["cost"] = costs
        info["velocity"] = np.array([velocity])
        return obs, np.array([reward]), np.array([terminated]), np.array([truncated]), info

    def _simulate_with_contact_forces(self) -> None:
        """The frame-skip simulation with v4's mj_rnePostConstraint after it (module docstring): the
        batch runs all but the last substep on its threads; the last runs on scratch MjData, one
        simulation after another on each of up to ``nthread`` threads (mj_step releases the GIL),
        and the fields the task reads are copied out. With one thread, all substeps run there."""
        rows, scratches, chunks = self._batch.state, self._scratches, self._chunks
        if len(scratches) == 1:
            # One thread: the whole simulation on the scratch MjData, as a one-thread batch would
            # run it on one MjData, and that MjData stays in the caches from substep to substep.
            scratches[0].finish_steps(rows, *chunks[0], nstep=self.frame_skip)
            return
        if self.frame_skip > 1:
            self._batch.step(nstep=self.frame_skip - 1)
        if self._pool is None or self._pool_pid != os.getpid():  # none yet, or this is a forked child
            self._pool = ThreadPoolExecutor(len(scratches) - 1, thread_name_prefix="velocity-last-substep")
            self._pool_pid = os.getpid()
        futures = [self._pool.submit(scratch.finish_steps, rows, *chunk) for scratch, chunk in zip(scratches[1:], chunks[1:])]
        scratches[0].finish_steps(rows, *chunks[0])
        for future in futures:
            future.result()

    def _forward_on_scratch(self, ids: np.ndarray) -> None:
        """mj_forward of sub-envs ``ids`` on a scratch MjData (resets: no threads)."""
        self._scratches[0].forward(self._batch.state, ids)

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Set every sub-env's joint positions (N, nq) and velocities (N, nv), then mj_forward, as v4's set_state."""
        qpos = finite_state_array("qpos", qpos, self._qpos.shape)
        qvel = finite_state_array("qvel", qvel, self._qvel.shape)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        if self.task.external_forces:
            self._forward_on_scratch(np.arange(self.num_envs))
        else:
            self._batch.forward()
        self._before = self._positions_of(slice(None))

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of every sub-env's joint positions (N, nq) and velocities (N, nv)."""
        return self._qpos.copy(), self._qvel.copy()

    def close_extras(self, **kwargs: Any) -> None:
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown()
            self._pool = None
        self._batch = None  # type: ignore[assignment]


class _Scratch:
    """A scratch MjData of the env and the (its field, the env's (N, k) array) pairs copied out of it
    after a simulation's last substep (``outputs``) and after a forward (``forward_outputs``: all but
    cfrc_ext, which mj_forward does not compute)."""

    def __init__(self, env: SafeVelocityVectorEnv) -> None:
        assert env._extras is not None and env._cfrc_ext is not None
        self.model = env.model
        self.data = data = mujoco.MjData(env.model)
        outputs = []
        start = 0
        for name in env._observed_fields:
            source = getattr(data, name).reshape(-1)  # views of the scratch MjData, made once
            outputs.append((name, source, env._extras[:, start:start + source.size]))
            start += source.size
        outputs.append(("cfrc_ext", data.cfrc_ext.reshape(-1), env._cfrc_ext.reshape(env.num_envs, -1)))
        if env._body_positions is not None:
            name = "xpos" if env.robot.velocity_rule == "torso_xy" else "xipos"
            outputs.append((name, getattr(data, name).reshape(-1), env._body_positions.reshape(env.num_envs, -1)))
        self.outputs = [(source, target) for _, source, target in outputs]
        self.forward_outputs = [(source, target) for name, source, target in outputs if name != "cfrc_ext"]

    def finish_steps(self, rows: np.ndarray, start: int, stop: int, nstep: int = 1) -> None:
        """The last ``nstep`` substeps of simulations start, ..., stop - 1, then mj_rnePostConstraint,
        as v4's do_simulation: each row in, mj_step, the row out, its fields copied out."""
        model, data, spec, outputs = self.model, self.data, mujoco.mjtState.mjSTATE_INTEGRATION, self.outputs
        set_state, get_state, mj_step, rne = mujoco.mj_setState, mujoco.mj_getState, mujoco.mj_step, mujoco.mj_rnePostConstraint
        for i in range(start, stop):
            row = rows[i]
            set_state(model, data, row, spec)
            mj_step(model, data, nstep)
            rne(model, data)
            get_state(model, data, row, spec)
            for source, target in outputs:
                target[i] = source

    def forward(self, rows: np.ndarray, ids: np.ndarray) -> None:
        """mj_forward of simulations ``ids``; their rows get the result's state part
        (qacc_warmstart), their fields are copied out, cfrc_ext left as it was."""
        model, data, spec = self.model, self.data, mujoco.mjtState.mjSTATE_INTEGRATION
        for i in ids.tolist():
            row = rows[i]
            mujoco.mj_setState(model, data, row, spec)
            mujoco.mj_forward(model, data)
            mujoco.mj_getState(model, data, row, spec)
            for source, target in self.forward_outputs:
                target[i] = source


def make_velocity_vector(num_envs: int, **kwargs: Any) -> SafeVelocityVectorEnv:
    """Vector entry point of the six velocity ids (the registration passes ``robot=``)."""
    return SafeVelocityVectorEnv(num_envs, **kwargs)
