"""Episodes as rerun columns: :class:`EpisodeRecorder` buffers states, actions, rewards and costs and
sends them per entity; :func:`record_episodes` runs and records a task's episodes, and
:func:`qpos_from_observations` asks a task for the joint positions behind its observations.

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
import numbers
from typing import Any, Callable, NamedTuple, Optional, Protocol, Sequence

import gymnasium
import numpy as np
import rerun as rr

from safe_suite.recording.scene import MujocoScene, _entity_name

DEFAULT_FLUSH_EVERY_STEPS = 20_000
"""Steps an ``EpisodeRecorder`` buffers before sending (amortises the per-entity send cost)."""

LIMIT_RGBA = (230, 30, 30, 255)
COST_RGBA = (150, 150, 150, 255)  # a step's cost: grey
EPISODE_COST_RGBA = (40, 110, 220, 255)  # the running episode cost: blue
VELOCITY_RGBA = (40, 110, 220, 255)  # the measured velocity: blue, against the threshold in LIMIT_RGBA

_SCALARS = rr.Scalars.descriptor_scalars()
_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_TEXT = rr.TextLog.descriptor_text()


class ReplayableTask(Protocol):
    """What a task offers for its replays: training traces carry observations, not MuJoCo states."""

    def qpos_from_observations(self, observations: np.ndarray) -> np.ndarray:
        """The joint positions (S, nq) behind raw observations (S, obs_dim) of one episode, s_0 .. s_L."""
        ...


def qpos_from_observations(env: gymnasium.Env, observations: np.ndarray) -> np.ndarray:
    """The joint positions (S, nq) behind raw observations (S, obs_dim) of one episode of one of
    the suite's tasks, s_0 .. s_L in order.

    Training traces carry observations, not MuJoCo states; a replay needs qpos only (poses follow
    by kinematics). Each task says how its observations map to joint positions, with its own
    ``qpos_from_observations(observations)`` method (:class:`ReplayableTask`): CartPole picks x and
    theta out of [x, x_dot, theta, theta_dot]; Acrobot takes the angles' arctan2 out of
    [cos t1, sin t1, cos t2, sin t2, t1_dot, t2_dot]; the velocity tasks rebuild qpos from
    Gymnasium's v4 layout, qpos then qvel (then more, for Humanoid). A new task adds that method to
    its class; the recorder stays as it is. A task without it: a one-line TypeError.
    """
    task = env.unwrapped
    observations = np.asarray(observations, dtype=np.float64)
    mapping = getattr(task, "qpos_from_observations", None)
    if not callable(mapping):
        name = type(task).__name__
        raise TypeError(f"{name} has no qpos_from_observations(observations) method, so its episodes cannot be replayed "
                        f"from observations; add one to {name} returning the joint positions (S, nq) behind them")
    qpos = np.asarray(mapping(observations), dtype=np.float64)
    expected = (len(observations), task.model.nq)
    if qpos.shape != expected:
        raise ValueError(f"{type(task).__name__}.qpos_from_observations returned shape {qpos.shape} for "
                         f"{len(observations)} observations; expected {expected} (one qpos row per observation)")
    return qpos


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

