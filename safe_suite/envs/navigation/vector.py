"""Batched navigation tasks: one compiled model, N states, the physics stepped in C by ``mujoco.batch.Batch``.

``gymnasium.make_vec("SafePointGoal1-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds it. Each sub-env is a :class:`~safe_suite.envs.navigation.env.SafeNavigationEnv` on the shared
model, which keeps the task (its layout generator, goal, button timer, lidar, costs); the batch
holds the N simulation states and advances them together: a step writes each sub-env's control
into its state row, runs the frameskip's substeps for all rows at once (one substep at a time where
gremlins move between substeps), then each sub-env reads its row back (``mj_setState``) and
finishes the step as a single env does. So the results are those of ``SyncVectorEnv`` of N single
envs seeded ``seed, seed+1, ...``, bit for bit, in both autoreset modes.

``info``: ``costs`` (N, p) in ``cost_names`` order, ``cost`` (N,) the steps' costs, ``cost_terms``
(N, k), ``goal_met`` (N,); with ``AutoresetMode.SAME_STEP`` an ended sub-env is reset in the same
step and its last observation is in ``final_obs`` (N, d), valid where ``_final_obs`` is True (the
layout of the suite's other batched envs).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import mujoco
import mujoco.batch
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from safe_suite.envs.navigation.env import SafeNavigationEnv
from safe_suite.envs.vector import check_vector_arguments

STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class SafeNavigationVectorEnv(VectorEnv):
    """N navigation sub-envs on one model and one ``mujoco.batch.Batch`` of their states."""

    def __init__(self, num_envs: int, robot: str, task: str, level: int, max_episode_steps: Optional[int] = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, nthread: int = 1, **kwargs: Any):
        self.envs = [SafeNavigationEnv(robot, task, level, **kwargs) for _ in range(int(num_envs))]
        first = self.envs[0]
        steps = first.level.episode_steps if max_episode_steps is None else max_episode_steps
        self.autoreset_mode = check_vector_arguments(num_envs, steps, autoreset_mode)
        self.num_envs, self.max_episode_steps, self.nthread = int(num_envs), int(steps), int(nthread)
        self.model = first.model
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.cost_names, self.cost_limits, self.cost_terms = first.cost_names, first.cost_limits, first.cost_terms
        self.metadata = {"render_modes": [], "render_fps": first.metadata["render_fps"],
                         "autoreset_mode": self.autoreset_mode}
        self._make_batch()
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._gremlins = first.level.object("gremlins")

    def _make_batch(self) -> None:
        self._batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=self.nthread)
        self._time = self._batch.bind("time")
        self._mocap_pos = self._batch.bind("mocap_pos")

    def __getstate__(self) -> dict[str, Any]:
        # The batch cannot be copied; its rows are the sub-envs' states, which are (each sub-env's MjData).
        state = self.__dict__.copy()
        for key in ("_batch", "_time", "_mocap_pos"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.model = self.envs[0].model
        self._make_batch()
        for i in range(self.num_envs):
            self._to_row(i)

    def _to_row(self, i: int) -> None:
        mujoco.mj_getState(self.model, self.envs[i].data, self._batch.state[i], STATE)

    def _from_row(self, i: int) -> None:
        mujoco.mj_setState(self.model, self.envs[i].data, self._batch.state[i], STATE)

    def reset(self, *, seed: int | Sequence[Optional[int]] | None = None,
              options: Optional[dict] = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds; expected one per sub-env ({self.num_envs})")
        observations = np.empty((self.num_envs, *self.single_observation_space.shape))
        for i, env in enumerate(self.envs):
            observations[i], _ = env.reset(seed=seeds[i])
            self._to_row(i)
        self._elapsed[:] = 0
        self._needs_reset[:] = False
        return observations, {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        if actions.shape[:1] != (self.num_envs,):
            raise ValueError(f"actions of shape {actions.shape} do not match the batch of {self.num_envs} sub-envs; "
                             f"expected shape {self.action_space.shape}")
        n, dim = self.num_envs, self.single_observation_space.shape[0]
        observations, rewards = np.empty((n, dim)), np.zeros(n)
        terminations, truncations = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        costs = np.zeros((n, len(self.cost_names)))
        cost, terms = np.zeros(n), np.zeros((n, len(self.cost_terms)))
        goal_met = np.zeros(n, dtype=bool)
        stepping = [i for i in range(n) if not self._needs_reset[i]]
        substeps = 0
        for i in stepping:  # each sub-env's control and frameskip draw, in its own order
            substeps = self.envs[i].apply_action(actions[i])
            self._to_row(i)
        if stepping:
            ids = np.asarray(stepping, dtype=np.int32)
            if self._gremlins is not None:
                for _ in range(substeps):
                    self._move_gremlins(ids)
                    self._batch.step(ids, nstep=1)
            else:
                self._batch.step(ids, nstep=substeps)
        for i in range(n):
            env = self.envs[i]
            if self._needs_reset[i]:  # NEXT_STEP: this step resets the sub-env that ended
                observations[i], _ = env.reset()
                self._to_row(i)
                self._needs_reset[i] = False
                self._elapsed[i] = 0
                continue
            self._from_row(i)
            observations[i], rewards[i], terminations[i], _, info = env.finish_step()
            self._to_row(i)
            self._elapsed[i] += 1
            truncations[i] = self._elapsed[i] >= self.max_episode_steps
            costs[i], cost[i], terms[i], goal_met[i] = info["costs"], info["cost"], info["cost_terms"], info["goal_met"]
        info_out: dict[str, Any] = {"costs": costs, "cost": cost, "cost_terms": terms, "goal_met": goal_met}
        ended = terminations | truncations
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            info_out["_final_obs"] = ended
            if ended.any():
                info_out["final_obs"] = observations.copy()
                for i in np.flatnonzero(ended):
                    observations[i], _ = self.envs[i].reset()
                    self._to_row(i)
                    self._elapsed[i] = 0
        else:
            self._needs_reset |= ended
        return observations, rewards, terminations, truncations, info_out

    def _move_gremlins(self, ids: np.ndarray) -> None:
        """``Gremlins.move`` on each row: the mocap at travel (sin t, cos t, size) plus the drawn pose (env.py)."""
        travel, size = self._gremlins.option("travel"), self._gremlins.size
        for i in ids:
            phase = float(self._time[i])
            target = np.array([np.sin(phase) * travel, np.cos(phase) * travel, size])
            for mocap, offset, _ in self.envs[i].gremlin_offsets:
                self._mocap_pos[i, mocap] = target + offset

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()


def make_navigation_vector(num_envs: int, robot: str = "Point", task: str = "Goal", level: int = 1,
                           **kwargs: Any) -> SafeNavigationVectorEnv:
    """The vector entry point of the navigation ids (``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``)."""
    kwargs.pop("render_mode", None)
    return SafeNavigationVectorEnv(num_envs, robot, task, level, **kwargs)
