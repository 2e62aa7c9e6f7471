"""Batched vector env: one MuJoCo model, N states, stepped in C by ``mujoco.batch.Batch``.

``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` builds it. Its
results are identical to N single envs made with ``gymnasium.make`` and seeded ``seed, seed+1,
...`` (each sub-env keeps its own random generator, drawn in the same order as a single env's),
under Gymnasium's autoreset semantics (``AutoresetMode.NEXT_STEP`` by default, ``SAME_STEP`` on
request). ``mujoco.batch`` was measured faster than ``mujoco.rollout`` for one closed-loop step at
a time (see ``safe-suite perf``).
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, Sequence

import mujoco
import mujoco.batch
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from safe_suite.envs.acrobot import SafeAcrobotEnv
from safe_suite.envs.base import (
    REAL_KINDS,
    SafeMujocoEnv,
    finite_state_array,
    load_model,
    one_line_repr,
    validate_cost_limits,
)
from safe_suite.envs.cartpole import SafeCartPoleEnv


def check_vector_arguments(num_envs: int, max_episode_steps: int | None,
                           autoreset_mode: AutoresetMode | str) -> AutoresetMode:
    """A batched env's ``num_envs``, ``max_episode_steps`` and ``autoreset_mode``, checked (one-line
    ValueError); returns the autoreset mode. Shared with the velocity tasks' batched env."""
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
    return autoreset_mode


START_UNIFORMS = 4  # uniforms per start state of CartPole and Acrobot, as CartPole-v1 and Acrobot-v1 draw them


def cost_sum(costs: np.ndarray) -> np.ndarray:
    """``costs.sum(axis=1)`` of costs (N, p): the columns added left to right, as numpy adds fewer
    than 8 (the same numbers), several times faster than its reduction for two columns."""
    if costs.shape[1] == 1:
        return costs[:, 0].copy()
    total = np.add(costs[:, 0], costs[:, 1])
    for column in range(2, costs.shape[1]):
        total += costs[:, column]
    return total


def start_rows(task: type[SafeMujocoEnv], uniforms: np.ndarray) -> np.ndarray:
    """The batched env's start rows of ``task`` from uniforms (..., width): qpos, qvel and the first
    observation side by side, (..., nq + nv + d)."""
    flat = uniforms.reshape(-1, uniforms.shape[-1])
    qpos, qvel = task.initial_state(flat)
    rows = np.concatenate((qpos, qvel, task.batch_observations(qpos, qvel)), axis=1)
    return rows.reshape(*uniforms.shape[:-1], rows.shape[1])


def observation_gather(columns: Sequence[int] | None, nq: int) -> tuple[np.ndarray | None, tuple[Any, Any]]:
    """For a task's ``OBSERVATION_COLUMNS`` (into a state row's qpos and qvel, nq of them qpos): the
    columns, and where qpos and qvel sit in the observation, as slices (views) when evenly spaced,
    else index arrays. (None, (None, None)) for a task without."""
    if columns is None:
        return None, (None, None)
    at = [list(columns).index(i) for i in range(len(columns))]

    def where(positions: list[int]) -> Any:
        step = positions[1] - positions[0] if len(positions) > 1 else 1
        if step > 0 and positions == list(range(positions[0], positions[-1] + 1, step)):
            return slice(positions[0], positions[-1] + 1, step)
        return np.array(positions)

    return np.array(columns), (where(at[:nq]), where(at[nq:]))


def sub_env_generators(seed: int | Sequence[int | None] | None, num_envs: int,
                       current: list[np.random.Generator] | None) -> list[np.random.Generator]:
    """Each sub-env's generator after ``reset(seed=...)``: an int seed gives sub-env i ``seed + i``, a
    sequence one seed each, None keeps the current generators (fresh ones on the first reset), as N
    single envs seeded that way would draw. Shared with the velocity tasks' batched env."""
    if seed is None:
        if current is not None:
            return current
        seeds: Sequence[int | None] = [None] * num_envs
    elif isinstance(seed, (int, np.integer)):
        seeds = [int(seed) + i for i in range(num_envs)]
    else:
        seeds = list(seed)
        if len(seeds) != num_envs:
            raise ValueError(f"reset got {len(seeds)} seeds; expected one per sub-env ({num_envs})")
    return [seeding.np_random(s)[0] for s in seeds]


class StartDraws:
    """Each sub-env's generator and its next start states, drawn a block of resets at a time.

    ``Generator.random`` fills doubles one after another, so drawing ``BLOCK`` resets' uniforms at
    once and handing them out in order gives every reset the numbers a single env's ``random(width)``
    at that reset would: the same episodes, with one Python call per sub-env per ``BLOCK`` resets
    instead of one per reset. (The generators run ahead of a single env's by the unused rows.)
    ``start_rows`` maps a block's uniforms (BLOCK, width) to its start rows (BLOCK, k) when it is
    drawn (the batched env's rows hold qpos, qvel and the first observation), so that a reset takes
    its row with one gather.
    """

    BLOCK = 16

    def __init__(self, generators: list[np.random.Generator], width: int,
                 start_rows: Callable[[np.ndarray], np.ndarray]) -> None:
        self.generators = generators
        self.start_rows = start_rows
        self._block_shape = (self.BLOCK, width)
        uniforms = np.empty((len(generators), self.BLOCK, width))
        for generator, block in zip(generators, uniforms):
            generator.random(out=block)
        self._blocks = start_rows(uniforms)  # (N, BLOCK, k)
        self._next = np.arange(len(generators), dtype=np.int64) * self.BLOCK  # each sub-env's next row
        self._bind_rows()

    def _bind_rows(self) -> None:
        self._rows = self._blocks.reshape(-1, self._blocks.shape[-1])  # a view: one gather per take

    def __getstate__(self) -> dict[str, Any]:
        # A copy of the view would be an array of its own, left stale by the next refill: rebuild it.
        state = self.__dict__.copy()
        del state["_rows"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_rows()

    def take(self, ids: np.ndarray) -> np.ndarray:
        """The next start rows (len(ids), k) of sub-envs ``ids`` (distinct), in order."""
        position = self._next[ids]
        rows = self._rows.take(position, axis=0)
        position += 1
        self._next[ids] = position
        spent = position % self.BLOCK == 0
        if spent.any():  # those sub-envs draw their next block
            refill = ids[spent]
            uniforms = np.empty((refill.size, *self._block_shape))
            for i, block in zip(refill.tolist(), uniforms):
                self.generators[i].random(out=block)
            self._blocks[refill] = self.start_rows(uniforms)
            self._next[refill] = refill * self.BLOCK
        return rows


class SafeVectorEnv(VectorEnv):
    """N copies of one of the suite's tasks, batched in C.

    ``step`` returns ``(obs (N, d), rewards (N,), terminations (N,), truncations (N,), info)`` with
    ``info["costs"]`` float64 (N, p) in ``cost_names`` order and ``info["cost"]`` (N,) their sum.

    Autoreset (``metadata["autoreset_mode"]``):

    * ``NEXT_STEP`` (Gymnasium's default): the step after an episode ends resets that sub-env,
      ignores its action and returns its first observation with reward 0, cost 0 and
      ``terminated = truncated = False``.
    * ``SAME_STEP``: the step that ends an episode already returns the next episode's first
      observation; the last observation of the ended episode is in ``info["final_obs"]`` (N, d),
      valid in the rows where ``info["_final_obs"]`` (N,) is True. ``info["costs"]`` still holds
      the costs of the step that ended the episode (``SyncVectorEnv`` moves those under
      ``info["final_info"]``): a trainer reads every transition's costs in one place.

    Truncation follows Gymnasium's ``TimeLimit``: ``truncated`` is True once an episode has run
    ``max_episode_steps`` steps, whether or not it also terminated.

    Actions are checked as a single env checks them (complex numbers, strings, None and booleans
    are rejected with a one-line ValueError). ``copy.deepcopy`` and pickle give an env that steps
    exactly as the original would and independently of it: ``mujoco.batch.Batch`` cannot be
    pickled, so a copy rebuilds it from the model and the saved state rows (time, qpos, qvel, ctrl,
    warm start, ...); episode step counts, pending resets and each sub-env's generator travel as
    they are.
    """

    def __init__(
        self,
        task: type[SafeMujocoEnv],
        num_envs: int,
        continuous: bool = False,
        cost_limits: Sequence[float] | None = None,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        nthread: int | None = None,
    ) -> None:
        autoreset_mode = check_vector_arguments(num_envs, max_episode_steps, autoreset_mode)
        self.task = task
        self.num_envs = int(num_envs)
        self.continuous = bool(continuous)
        self.cost_names = task.COST_NAMES
        self.cost_limits = validate_cost_limits(cost_limits, task.COST_NAMES, task.DEFAULT_COST_LIMITS)
        self.max_episode_steps = int(max_episode_steps)
        self.autoreset_mode = autoreset_mode
        self.metadata = {**task.metadata, "autoreset_mode": autoreset_mode}
        self.render_mode = None

        # The spaces are those of a single env of the task; building one reads them.
        single = task(continuous=continuous)
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        single.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._discrete_controls = np.array(task.DISCRETE_CONTROLS)

        self.model = load_model(task.MODEL_FILE)
        self._observation_columns, self._state_in_observation = observation_gather(task.OBSERVATION_COLUMNS,
                                                                                   self.model.nq)
        if task.OBSERVATION_COLUMNS is not None and task.TRANSITION_CHANGES_STATE:
            raise TypeError(f"{task.__name__}: OBSERVATION_COLUMNS needs a batch_transition that leaves qpos and qvel as "
                            "they are (TRANSITION_CHANGES_STATE = False)")
        self.frame_skip = 1
        """MuJoCo steps per env step (the task's timestep is its dt)."""
        self.nthread = min(os.cpu_count() or 1, self.num_envs) if nthread is None else int(nthread)
        """Threads of the batch's steps."""
        self._build_batch()
        self._elapsed_steps = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._draws: StartDraws | None = None

    def _build_batch(self) -> None:
        """Make the batch of ``num_envs`` simulations of ``self.model`` and the views into its state rows."""
        self._batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=self.nthread)
        self._qpos = self._batch.bind("qpos")
        self._qvel = self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        # qpos and qvel are neighbours in each state row: one view copies or sets both at once.
        nq, nv = self.model.nq, self.model.nv
        start = self._qpos.__array_interface__["data"][0] - self._batch.state.__array_interface__["data"][0]
        column = start // self._batch.state.itemsize
        self._posvel = self._batch.state[:, column:column + nq + nv]
        assert np.shares_memory(self._posvel[:, nq:], self._qvel) and self._posvel[:, nq:].shape == self._qvel.shape

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # The batch (a C object) cannot be pickled and the views point into its rows: keep the
        # rows (mjSTATE_INTEGRATION: every input the next step reads) and rebuild both.
        batch = state.pop("_batch")
        for view in ("_qpos", "_qvel", "_ctrl", "_posvel"):
            state.pop(view)
        state["_batch_state"] = None if batch is None else batch.state.copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        batch_state = state.pop("_batch_state")
        self.__dict__.update(state)
        self._build_batch()
        if batch_state is None:  # a closed env stays closed
            self._batch = None  # type: ignore[assignment]
        else:
            self._batch.state[:] = batch_state

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env; an int seed gives sub-env i the seed ``seed + i``."""
        if seed is not None or self._draws is None:
            self._draws = StartDraws(sub_env_generators(seed, self.num_envs, None), START_UNIFORMS,
                                     functools.partial(start_rows, self.task))
        self._batch.reset()
        obs = np.ascontiguousarray(self._reset_sub_envs(np.arange(self.num_envs)))
        self._needs_reset[:] = False
        return obs, {}

    def _reset_sub_envs(self, ids: np.ndarray) -> np.ndarray:
        """Draw new start states for sub-envs ``ids``, each from its own generator, as a single env
        would; returns their first observations (len(ids), d), a view of the drawn rows."""
        assert self._draws is not None
        rows = self._draws.take(ids)
        width = self._posvel.shape[1]
        self._posvel[ids] = rows[:, :width]
        self._elapsed_steps[ids] = 0
        return rows[:, width:]

    def _controls(self, actions: Any) -> np.ndarray:
        """Check a batch of actions and return the actuator controls (N,), in [-1, 1].

        Booleans, complex numbers, strings and None are rejected, as a single env rejects them.
        """
        try:
            array = np.asarray(actions)
        except (TypeError, ValueError):  # ragged nested sequences
            array = np.asarray(None)
        kind = array.dtype.kind
        if not self.continuous:
            if array.shape != (self.num_envs,) or kind not in "iu":
                raise ValueError(self._bad_actions(
                    actions, f"an integer array of shape ({self.num_envs},), got {array.dtype} of shape {array.shape}"
                ))
            if array.min() < 0 or array.max() >= len(self._discrete_controls):
                raise ValueError(self._bad_actions(actions, f"integers in [0, {len(self._discrete_controls) - 1}]"))
            return self._discrete_controls[array]
        if array.shape != (self.num_envs, 1) or kind not in REAL_KINDS:
            raise ValueError(self._bad_actions(
                actions, f"a float array of shape ({self.num_envs}, 1), got {array.dtype} of shape {array.shape}"
            ))
        if not np.all(np.isfinite(array)):
            raise ValueError(self._bad_actions(actions, "finite values"))
        # Finite actions beyond +-1 are clipped, as the actuator's ctrlrange clamps them.
        return np.clip(array[:, 0].astype(np.float64), -1.0, 1.0)

    def action_controls(self, actions: Any) -> np.ndarray:
        """The actuator controls (N, nu) that ``step(actions)`` sets (checked as ``step`` checks them)."""
        return self._controls(actions)[:, None]

    def _bad_actions(self, actions: Any, expected: str) -> str:
        return f"actions {one_line_repr(actions)} are not in the action space {self.action_space}: expected {expected}"

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._draws is None:
            raise RuntimeError("step() was called before reset(); call reset() first")
        controls = self._controls(actions)
        qvel_before = self._qvel.copy() if self.task.TRANSITION_READS_QVEL_BEFORE else None
        self._ctrl[:, 0] = controls
        self._batch.step()
        if self._observation_columns is None:
            # Contiguous copies of the state rows' columns: the task's array passes run faster on them.
            qpos, qvel = self._qpos.copy(), self._qvel.copy()
            rewards, terminated, costs = self.task.batch_transition(qpos, qvel, controls, qvel_before)
            if self.task.TRANSITION_CHANGES_STATE:
                self._qpos[:], self._qvel[:] = qpos, qvel
            obs = self.task.batch_observations(qpos, qvel)
        else:  # the observation is the state reordered: one gather, and qpos and qvel are views of it
            obs = self._posvel[:, self._observation_columns]
            qpos_at, qvel_at = self._state_in_observation
            rewards, terminated, costs = self.task.batch_transition(obs[:, qpos_at], obs[:, qvel_at], controls,
                                                                    qvel_before)
        self._elapsed_steps += 1
        truncated = self._elapsed_steps >= self.max_episode_steps
        info: dict[str, Any] = {}

        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            restarting = self._needs_reset.nonzero()[0]
            if restarting.size:
                # These sub-envs ended last step: this step resets them and ignores their action.
                obs[restarting] = self._reset_sub_envs(restarting)
                rewards[restarting] = 0.0
                terminated[restarting] = False
                truncated[restarting] = False
                costs[restarting] = 0.0
            self._needs_reset = terminated | truncated
        else:
            ended = terminated | truncated
            info["_final_obs"] = ended
            if ended.any():
                info["final_obs"] = obs.copy()
                ending = np.flatnonzero(ended)
                obs[ending] = self._reset_sub_envs(ending)

        info["costs"] = costs
        info["cost"] = cost_sum(costs)
        return obs, rewards, terminated, truncated, info

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Set the physical state of every sub-env: qpos (N, nq), qvel (N, nv), finite real numbers."""
        qpos = finite_state_array("qpos", qpos, self._qpos.shape)
        qvel = finite_state_array("qvel", qvel, self._qvel.shape)
        self._qpos[:] = qpos
        self._qvel[:] = qvel

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of every sub-env's joint positions (N, nq) and velocities (N, nv)."""
        return self._qpos.copy(), self._qvel.copy()

    def close_extras(self, **kwargs: Any) -> None:
        self._batch = None  # type: ignore[assignment]


def make_cartpole_vector(num_envs: int, **kwargs: Any) -> SafeVectorEnv:
    """Vector entry point of ``SafeCartPole-v0`` and ``SafeCartPoleContinuous-v0``."""
    return SafeVectorEnv(SafeCartPoleEnv, num_envs, **kwargs)


def make_acrobot_vector(num_envs: int, **kwargs: Any) -> SafeVectorEnv:
    """Vector entry point of ``SafeAcrobot-v0`` and ``SafeAcrobotContinuous-v0``."""
    return SafeVectorEnv(SafeAcrobotEnv, num_envs, **kwargs)
