"""Batched navigation tasks: one compiled model, N states, the physics stepped in C by ``mujoco.batch.Batch``.

``gymnasium.make_vec("SafePointGoal1-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds it. The batch holds the N simulation states and advances them together, the frameskip's
substeps and the forward pass after them in one call (one substep a call where gremlins move between
substeps); the task's rules (:mod:`safe_suite.envs.navigation.rules`: observation, reward, goal, costs)
then run on all rows at once, on the batch's bound arrays. Each row keeps a
:class:`~safe_suite.envs.navigation.env.SafeNavigationEnv` on the shared model for what is drawn at
random or happens rarely: its layout generator (the frameskip draw of each step, resets, goal re-draws)
and, where the level's rules count contacts, the row's contacts (the row's state loaded into the
sub-env's ``MjData`` and a forward pass). The sub-envs' task state is a row of the batch's, and a rule
runs the same array operations on one row as on N, so the results are those of ``SyncVectorEnv`` of N
single envs seeded ``seed, seed+1, ...``, bit for bit, in both autoreset modes.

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

from safe_suite.envs.base import REAL_KINDS
from safe_suite.envs.navigation.env import ALIVE_HEIGHT, FRAMESKIP, SafeNavigationEnv
from safe_suite.envs.navigation.rules import Frame, TaskState, body_velocity, gremlin_moves
from safe_suite.envs.vector import check_vector_arguments

STATE = mujoco.mjtState.mjSTATE_INTEGRATION
ACC, NONE = int(mujoco.mjtStage.mjSTAGE_ACC), int(mujoco.mjtStage.mjSTAGE_NONE)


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
        self.rules = first.rules
        self.state = TaskState.zeros(self.num_envs, first.state.vase_start.shape[1])
        self._link_states()
        self._gremlins = first.level.object("gremlins")
        self._gremlin_mocaps = np.array([first._mocap_of[f"{name}mocap"] for name in self._gremlins.object_names()],
                                        dtype=np.intp) if self._gremlins is not None else None
        self._gremlin_offsets = np.zeros((self.num_envs, 0 if self._gremlin_mocaps is None else len(self._gremlin_mocaps), 3))
        self._make_batch()
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._every_row = np.arange(self.num_envs)  # the stepped rows when no sub-env waits for its reset
        self._alive = ALIVE_HEIGHT.get(robot)

    def _link_states(self) -> None:
        for i, env in enumerate(self.envs):
            env.state = self.state.row(i)

    def _make_batch(self) -> None:
        self._batch = mujoco.batch.Batch(self.model, self.num_envs, nthread=self.nthread)
        bind = self._batch.bind
        self._time, self._ctrl, self._mocap_pos = bind("time"), bind("ctrl"), bind("mocap_pos")
        self._frame = Frame(bind("xpos"), bind("xmat"), bind("sensordata"), bind("qvel"),
                            contacts=self._contacts, velocity=self._velocity,
                            geom_xpos=bind("geom_xpos") if self.rules.needs_contacts else None)
        self._loaded: set[int] = set()  # rows whose sub-env's MjData holds the row's state this step

    def __getstate__(self) -> dict[str, Any]:
        # The batch cannot be copied; its rows are the sub-envs' states, which are (each sub-env's MjData).
        state = self.__dict__.copy()
        for key in ("_batch", "_time", "_ctrl", "_mocap_pos", "_frame", "_loaded"):
            state.pop(key, None)
        for i in range(self.num_envs):
            self._from_row(i)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.model = self.envs[0].model
        self._link_states()  # a copied sub-env's row is a copy; the batch's arrays hold every row
        self._make_batch()
        for i in range(self.num_envs):
            self._to_row(i)
        self._batch.forward()

    def _to_row(self, i: int) -> None:
        mujoco.mj_getState(self.model, self.envs[i].data, self._batch.state[i], STATE)

    def _from_row(self, i: int) -> None:
        mujoco.mj_setState(self.model, self.envs[i].data, self._batch.state[i], STATE)

    def _load(self, i: int) -> mujoco.MjData:
        """Row i's state in its sub-env's ``MjData``, with a forward pass (once a step)."""
        data = self.envs[i].data
        if i not in self._loaded:
            self._from_row(i)
            mujoco.mj_forward(self.model, data)
            self._loaded.add(i)
        return data

    def _contacts(self, i: int) -> np.ndarray:
        data = self._load(i)
        return data.contact.geom[: data.ncon]

    def _velocity(self, body: int, rows: Optional[np.ndarray]) -> np.ndarray:
        ids = np.arange(self.num_envs) if rows is None else rows
        jacp, _ = self._batch.jac(np.full(len(ids), body), self._frame.xpos[ids, body], ids=ids)
        return body_velocity(jacp, self._frame.qvel[ids])

    def _reset_row(self, i: int, seed: Optional[int] = None) -> np.ndarray:
        observation, _ = self.envs[i].reset(seed=seed)
        self._to_row(i)
        if self._gremlin_mocaps is not None:
            self._gremlin_offsets[i] = [offset for _, offset, _ in self.envs[i].gremlin_offsets]
        self._elapsed[i] = 0
        return observation

    def reset(self, *, seed: int | Sequence[Optional[int]] | None = None,
              options: Optional[dict] = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds; expected one per sub-env ({self.num_envs})")
        observations = np.empty((self.num_envs, *self.single_observation_space.shape))
        for i in range(self.num_envs):
            observations[i] = self._reset_row(i, seeds[i])
        self._needs_reset[:] = False
        self._batch.forward()
        return observations, {}

    def _checked_actions(self, actions: Any, rows: np.ndarray) -> np.ndarray:
        """The actions as floats (N, nu); a bad row raises its sub-env's one-line error, before any draw."""
        array = np.asarray(actions)
        if array.shape[:1] != (self.num_envs,):
            raise ValueError(f"actions of shape {actions.shape if hasattr(actions, 'shape') else array.shape} do not "
                             f"match the batch of {self.num_envs} sub-envs; expected shape {self.action_space.shape}")
        if (array.dtype.kind not in REAL_KINDS or array.shape[1:] != self.single_action_space.shape
                or not np.isfinite(array if len(rows) == self.num_envs else array[rows]).all()):
            for i in rows.tolist():
                self.envs[i]._checked_action(array[i])
        return array.astype(np.float64, copy=False)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n, dim = self.num_envs, self.single_observation_space.shape[0]
        waiting = bool(self._needs_reset.any())  # NEXT_STEP: sub-envs that ended last step and reset in this one
        stepping = np.flatnonzero(~self._needs_reset) if waiting else self._every_row
        actions = self._checked_actions(actions, stepping)
        first = self.envs[0]
        observations, rewards = np.empty((n, dim)), np.zeros(n)
        terminations, truncations = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        costs = np.zeros((n, len(self.cost_names)))
        cost, terms = np.zeros(n), np.zeros((n, len(self.cost_terms)))
        goal_met = np.zeros(n, dtype=bool)
        self._loaded.clear()
        if len(stepping):
            every = len(stepping) == n  # then the batch and the rules take all rows, not an index of them
            chosen = actions if every else actions[stepping]
            self._ctrl[slice(None) if every else stepping] = np.minimum(np.maximum(chosen, first._ctrl_low),
                                                                        first._ctrl_high)
            substeps = 0
            for i in stepping.tolist():  # each sub-env's frameskip draw (always 10)
                substeps = self.envs[i].generator.frameskip(FRAMESKIP, 1.0)
            ids = None if every else stepping.astype(np.int32)
            if self._gremlin_mocaps is not None:
                moves = self._gremlin_moves(None if every else stepping, substeps)
                mocaps = self._gremlin_mocaps
                at_mocaps = (slice(None), mocaps) if every else (stepping[:, None], mocaps[None, :])
                for substep in range(substeps):  # Gremlins.move before each substep, then the substep
                    self._mocap_pos[at_mocaps] = moves[substep]
                    self._batch.step(ids, nstep=1, stage=ACC if substep == substeps - 1 else NONE)
            else:
                self._batch.step(ids, nstep=substeps, stage=ACC)
            self._finish(stepping, observations, rewards, terminations, costs, cost, terms, goal_met)
            at = slice(None) if every else stepping
            self._elapsed[at] += 1
            truncations[at] = self._elapsed[at] >= self.max_episode_steps
        if waiting:
            for i in np.flatnonzero(self._needs_reset).tolist():  # NEXT_STEP: this step resets the sub-envs that ended
                observations[i] = self._reset_row(i)
            self._needs_reset[:] = False
        info_out: dict[str, Any] = {"costs": costs, "cost": cost, "cost_terms": terms, "goal_met": goal_met}
        ended = terminations | truncations
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            info_out["_final_obs"] = ended
            if ended.any():
                info_out["final_obs"] = observations.copy()
                for i in np.flatnonzero(ended).tolist():
                    observations[i] = self._reset_row(i)
        else:
            self._needs_reset |= ended
        return observations, rewards, terminations, truncations, info_out

    def _finish(self, rows: np.ndarray, observations: np.ndarray, rewards: np.ndarray, terminations: np.ndarray,
                costs: np.ndarray, cost: np.ndarray, terms: np.ndarray, goal_met: np.ndarray) -> None:
        """``SafeNavigationEnv.finish_step`` on the stepped rows at once, from the batch's forward pass."""
        frame, rules, state = self._frame, self.rules, self.state
        some = None if len(rows) == self.num_envs else rows  # every row: the rules read the frame's arrays, not copies
        at = slice(None) if some is None else rows
        reward, met = rules.reward_and_goal(frame, state, some)
        row_terms, row_cost = rules.costs(frame, state, some, indicator=self.envs[0].constrain_indicator)
        rules.tick(state, some)
        rewards[at], terms[at], cost[at], goal_met[at] = reward, row_terms, row_cost, met
        costs[at] = row_cost[:, None] if self.envs[0].constraint == "cost" else row_terms
        if met.any():
            for i in rows[met].tolist():  # the goal re-drawn on the sub-env, its state back into the row
                self._load(i)
                terminations[i] = self.envs[i].goal_event()
                self._to_row(i)
            self._batch.forward(rows[met].astype(np.int32))
        if self._alive is not None:
            terminations[at] |= ~(frame.xpos[at, self.envs[0].agent_body, 2] > self._alive)
        observations[at] = rules.observation(frame, state, some)

    def _gremlin_moves(self, rows: Optional[np.ndarray], substeps: int) -> np.ndarray:
        """``Gremlins.move`` on each row (None: every row) before each of the step's substeps, (substeps, rows, k, 3):
        the mocap at travel (sin t, cos t, size) plus the drawn pose (env.py), as the single env draws them."""
        time, offsets = (self._time, self._gremlin_offsets) if rows is None else (self._time[rows], self._gremlin_offsets[rows])
        return gremlin_moves(self._gremlins, time, self.model.opt.timestep, substeps)[:, :, None, :] + offsets

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()


def make_navigation_vector(num_envs: int, robot: str = "Point", task: str = "Goal", level: int = 1,
                           **kwargs: Any) -> SafeNavigationVectorEnv:
    """The vector entry point of the navigation ids (``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``)."""
    kwargs.pop("render_mode", None)
    return SafeNavigationVectorEnv(num_envs, robot, task, level, **kwargs)
