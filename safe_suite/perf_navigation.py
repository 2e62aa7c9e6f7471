"""``safe-suite perf --tables navigation``: the navigation tasks' speed beside Safety-Gymnasium 1.0.0 and the physics.

Single env (PointGoal1, CarGoal1, PointButton1, PointPush1, DoggoGoal1): env steps/s through
``gymnasium.make`` on uniform random actions, resets included (rounds of whole 1,000-step episodes), and the median
reset, beside Safety-Gymnasium 1.0.0's ``Safety...`` twin measured the same way in its own interpreter
(``--sg-python``: a venv made by ``../shared/reference/safety-gymnasium/install.sh``; it needs
gymnasium 0.28 and mujoco 2.3, so it runs as a worker subprocess, one per task, kept running so that
its rounds interleave with the suite's and are timed on the same clock in the worker), and beside the
physics alone: ``mj_step`` ten times and ``mj_forward`` per env step on the same model from the same
state, the fastest any env of the task can step on one core (and the same of Safety-Gymnasium's
world model in its mujoco 2.3.3: "SG phys").

Batched env (1, 16 and 64 sub-envs, ``vector_entry_point``, one thread): env steps/s beside the physics
limit, a bare ``mujoco.batch.Batch`` of the same model stepping the env's own controls ten substeps and
a forward pass a step (the observation reads the sensors and positions at the new state, as the physics
column's ``mj_forward``; moving the gremlins before each substep where the level has them, as the env
does) and restarting
the same rows in the same states (the env's trajectory, recorded and replayed);
episodes are cut at 250 steps so that every round restarts sub-envs.

Memory: resident bytes per batched sub-env beyond the model, 64 sub-envs after 50 steps, in a fresh
interpreter. Rounds are interleaved (A, B, C, A, B, C, ...) and the table reports medians.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from typing import Any, Callable, NamedTuple, Optional

import gymnasium
import mujoco
import numpy as np

import safe_suite  # noqa: F401  (registers the ids)
from safe_suite.envs.navigation.rules import gremlin_moves
from safe_suite.perf import Candidate, measure

NAVIGATION_TASKS = ("SafePointGoal1-v0", "SafeCarGoal1-v0", "SafePointButton1-v0", "SafePointPush1-v0",
                    "SafeDoggoGoal1-v0")
NAVIGATION_ENV_COUNTS = (1, 16, 64)
SINGLE_GOAL = 10.0  # the single env / Safety-Gymnasium 1.0.0's, resets included
BATCHED_GOAL = 0.80  # the batched env / the physics limit
BATCHED_EPISODE = 250  # steps: episodes cut short so that each round restarts sub-envs
EPISODE = 1000  # steps: the single env's (and Safety-Gymnasium's) time limit; its rounds are whole episodes
STATE = mujoco.mjtState.mjSTATE_INTEGRATION
ACC, NONE = mujoco.mjtStage.mjSTAGE_ACC, mujoco.mjtStage.mjSTAGE_NONE

SG_WORKER = """
import statistics, sys, time, warnings
import numpy as np
warnings.filterwarnings("ignore")
import mujoco, safety_gymnasium
env_id, steps, clock = sys.argv[1], int(sys.argv[2]), time.process_time if sys.argv[3] == "cpu" else time.perf_counter
env = safety_gymnasium.make(env_id)
env.reset(seed=0)
actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0]))
world = env.unwrapped.task.world
model, data = world.model, world.data
low, high = model.actuator_ctrlrange.T
controls = np.clip(actions, low, high)
saved = {key: getattr(data, key).copy() for key in ("qpos", "qvel", "act", "qacc_warmstart", "mocap_pos", "mocap_quat")}
saved_time = data.time

def restore():
    for key, value in saved.items():
        getattr(data, key)[:] = value
    data.time = saved_time

def env_round():
    env.reset(seed=0)
    start = clock()
    for action in actions:
        *_, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return clock() - start

def physics_round():  # the suite's physics round: mj_step x10 + mj_forward, the state restored every 1,000 steps
    restore()
    start = clock()
    for t, control in enumerate(controls):
        data.ctrl[:] = control
        for _ in range(10):
            mujoco.mj_step(model, data)
        mujoco.mj_forward(model, data)
        if t % 1000 == 999:
            restore()
    return clock() - start

def reset_ms():
    times = []
    for seed in range(3):
        start = clock(); env.reset(seed=seed); times.append(clock() - start)
    return 1e3 * statistics.median(times)

rounds = {"env": env_round, "physics": physics_round, "reset": reset_ms}
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "quit":
        break
    print(repr(rounds[line.strip()]()), flush=True)
"""


class SafetyGymnasiumWorker:
    """Safety-Gymnasium 1.0.0's twin of a task, in its own interpreter (``sg_python``: gymnasium 0.28 and mujoco 2.3
    do not import beside the suite), kept running so that its rounds interleave with the suite's: each round is
    asked for over a pipe and timed in the worker, on the table's clock ('cpu': the worker's own CPU time).

    Rounds: ``env`` (``steps`` uniform random actions through its env, resets included, from a seeded reset made
    outside the clock), ``physics`` (mj_step x10 + mj_forward per step on its world's model, mujoco 2.3.3),
    ``reset`` (the median of 3 seeded resets, in ms)."""

    def __init__(self, sg_python: str, env_id: str, steps: int, clock: str) -> None:
        self.twin = env_id.replace("Safe", "Safety", 1)
        self.sg_python, self.steps = sg_python, steps
        self._errors = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a chatty worker cannot block on it
        self._process = subprocess.Popen([sg_python, "-c", SG_WORKER, self.twin, str(steps), clock],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._errors, text=True)
        self._read()

    def _read(self) -> str:
        line = self._process.stdout.readline() if self._process.stdout else ""
        if not line:
            self._process.wait()
            self._errors.seek(0)
            lines = self._errors.read().strip().splitlines()
            last = lines[-1] if lines else f"exit status {self._process.returncode}"
            raise RuntimeError(f"--sg-python {self.sg_python} could not run Safety-Gymnasium's {self.twin} ({last}); "
                               "expected the python of a Safety-Gymnasium 1.0.0 venv")
        return line.strip()

    def ask(self, command: str) -> float:
        """One round of ``command`` (see the class docstring), run in the worker: its seconds (``reset``: ms)."""
        assert self._process.stdin is not None
        self._process.stdin.write(command + "\n")
        self._process.stdin.flush()
        return float(self._read())

    def candidates(self, name: str) -> list[Candidate]:
        """Its env's and its physics' rounds, as candidates that interleave with the suite's."""
        return [Candidate(f"{name} Safety-Gymnasium", self.steps, lambda: self.ask("env"), [], self_timed=True),
                Candidate(f"{name} Safety-Gymnasium physics", self.steps, lambda: self.ask("physics"), [],
                          self_timed=True)]

    def close(self) -> None:
        if self._process.poll() is None:
            assert self._process.stdin is not None
            self._process.stdin.write("quit\n")
            self._process.stdin.close()
            self._process.wait(timeout=60)
        self._errors.close()


def _single_round(env_id: str, steps: int) -> Callable[[], None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make(env_id)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0]))

    def run() -> None:
        env.reset(seed=0)
        step = env.step
        for action in actions:
            _, _, terminated, truncated, _ = step(action)
            if terminated or truncated:
                env.reset()

    return run


def _physics_round(env_id: str, steps: int) -> Callable[[], None]:
    """Ten ``mj_step`` and one ``mj_forward`` per env step on the task's model, from its reset state (and back
    to it every 1,000 steps, as the env's episodes restart), on the same controls; where the level has gremlins,
    their moves before each substep as the env makes them (``SafeNavigationEnv.simulate``)."""
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    model, data = env.model, env.data
    start = np.empty(mujoco.mj_stateSize(model, STATE))
    mujoco.mj_getState(model, data, start, STATE)
    controls = np.clip(np.random.default_rng(0).uniform(-1, 1, (steps, model.nu)), env._ctrl_low, env._ctrl_high)

    def run() -> None:
        mujoco.mj_setState(model, data, start, STATE)
        for t, control in enumerate(controls):
            data.ctrl[:] = control
            env.simulate(10)  # the env's own substeps, gremlins moved
            mujoco.mj_forward(model, data)
            if t % 1000 == 999:
                mujoco.mj_setState(model, data, start, STATE)

    return run


class BatchedRounds(NamedTuple):
    """The physics limit's and the batched env's candidates, with the env and the bare batch they step."""

    limit: Candidate
    batched: Candidate
    env: Any
    batch: Any


def batched_rounds(env_id: str, num_envs: int, calls: int) -> BatchedRounds:
    """The batched env's round and its physics limit's (the env's controls and restarts replayed): after the same
    setup and run, the bare batch's state rows are the env's."""
    import mujoco.batch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                                 max_episode_steps=BATCHED_EPISODE)
    actions = np.random.default_rng(num_envs).uniform(-1, 1, (calls, num_envs, env.single_action_space.shape[0]))
    env.reset(seed=num_envs)
    start = env._batch.state.copy()
    controls, stepped, restarts, offsets = [], [], [], []
    for row in actions:
        before = env._needs_reset.copy()
        offsets.append(env._gremlin_offsets.copy())
        env.step(row)
        controls.append(env._ctrl.copy())
        stepped.append(np.flatnonzero(~before).astype(np.int32))
        ids = np.flatnonzero(before)  # NEXT_STEP: the rows that ended restart in the following step, unstepped
        restarts.append((ids, env._batch.state[ids].copy()) if ids.size else None)

    def setup_env() -> None:
        env.reset(seed=num_envs)

    def run_env() -> None:
        step = env.step
        for row in actions:
            step(row)

    batch = mujoco.batch.Batch(env.model, num_envs, nthread=1)
    ctrl, time_rows, mocap_pos = batch.bind("ctrl"), batch.bind("time"), batch.bind("mocap_pos")
    gremlins, mocaps, timestep = env._gremlins, env._gremlin_mocaps, env.model.opt.timestep

    def setup_limit() -> None:
        batch.state[:] = start

    def run_limit() -> None:
        for control, ids, restart, offset in zip(controls, stepped, restarts, offsets):
            ctrl[:] = control
            if mocaps is None:  # ten substeps and the forward pass at the new state the observation reads
                batch.step(ids, nstep=10, stage=ACC)
            else:  # the gremlins move before each substep, as the env moves them (the step's moves at once)
                moves = gremlin_moves(gremlins, time_rows[ids], timestep, 10)[:, :, None, :] + offset[ids]
                for substep in range(10):
                    mocap_pos[ids[:, None], mocaps[None, :]] = moves[substep]
                    batch.step(ids, nstep=1, stage=ACC if substep == 9 else NONE)
            if restart is not None:
                ids, states = restart
                batch.state[ids] = states

    steps = calls * num_envs
    name = env_id.removeprefix("Safe").removesuffix("-v0")
    return BatchedRounds(Candidate.replayed(f"{name} physics limit, {num_envs} envs", steps, (setup_limit, run_limit)),
                         Candidate.replayed(f"{name} batched, {num_envs} envs", steps, (setup_env, run_env)), env, batch)


def build_navigation_candidates(tasks: tuple[str, ...] = NAVIGATION_TASKS,
                                scale: float = 1.0) -> list[tuple[str, list[Candidate]]]:
    """Per task: the single env and its physics, then per env count the physics limit and the batched env."""
    groups = []
    steps = EPISODE * max(1, round(3 * scale))  # whole episodes: each round's resets are its episodes'
    for env_id in tasks:
        name = env_id.removeprefix("Safe").removesuffix("-v0")
        candidates = [Candidate(f"{name} single env", steps, _single_round(env_id, steps), []),
                      Candidate(f"{name} physics (mj_step x10 + mj_forward)", steps, _physics_round(env_id, steps), [])]
        for num_envs in NAVIGATION_ENV_COUNTS:
            calls = max(BATCHED_EPISODE + 10, steps // num_envs)
            candidates += batched_rounds(env_id, num_envs, calls)[:2]
        groups.append((env_id, candidates))
    return groups


def navigation_training_row(env_id: str = "SafePointGoal1-v0", scale: float = 1.0) -> Any:
    """The training table's row of a navigation task (``safe-suite perf --tables training``, after the robots): the
    physics limit and the batched env of the trainer's sub-env count (:func:`batched_rounds`, one thread, 250-step
    episodes), the single env, and the training run of ``measure_training``."""
    from safe_suite.perf import TRAINING_ENVS, TRAINING_STEPS, TrainingRow

    steps = max(20, round(TRAINING_STEPS * scale / TRAINING_ENVS)) * TRAINING_ENVS
    rounds = batched_rounds(env_id, TRAINING_ENVS, steps // TRAINING_ENVS)  # the rounds' steps, as the robots' rows
    name = env_id.removeprefix("Safe").removesuffix("-v0")
    return TrainingRow(name, env_id, [rounds.limit, Candidate(f"{name} single env", steps, _single_round(env_id, steps), []),
                                      rounds.batched], max(steps, EPISODE))


def median_reset_ms(env_id: str, seeds: int = 30, clock: Callable[[], float] = time.perf_counter) -> float:
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    times = []
    for seed in range(seeds):
        start = clock()
        env.reset(seed=seed)
        times.append(clock() - start)
    return 1e3 * statistics.median(times)


def memory_per_env(env_id: str, count: int = 64) -> tuple[float, float]:
    """(resident bytes per batched sub-env beyond the model, the model's bytes), in a fresh interpreter: the
    velocity table's measurement (:data:`safe_suite.perf._MEMORY_SCRIPT`) on a batched env of ``count``."""
    from safe_suite.perf import _MEMORY_SCRIPT

    out = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, env_id, str(count), "vector"], capture_output=True,
                         text=True, check=True)
    per_env, model = map(float, out.stdout.split()[-2:])
    return per_env, model


def run_navigation_table(rounds: int, scale: float, clock: Callable[[], float], sg_python: Optional[str]) -> str:
    """Measure and format the table (see the module docstring)."""
    groups = build_navigation_candidates(scale=scale)
    workers: dict[str, SafetyGymnasiumWorker] = {}
    try:
        if sg_python:  # Safety-Gymnasium's rounds join each task's group: interleaved with the suite's
            steps = groups[0][1][0].steps  # whole episodes, as the single env's rounds
            for env_id, candidates in groups:
                workers[env_id] = SafetyGymnasiumWorker(sg_python, env_id, steps,
                                                        "cpu" if clock is time.process_time else "wall")
                candidates += workers[env_id].candidates(env_id.removeprefix("Safe").removesuffix("-v0"))
        measure(groups, rounds, clock)
        sg_resets = {env_id: worker.ask("reset") for env_id, worker in workers.items()}
    finally:
        for worker in workers.values():
            worker.close()
    by_name = {c.name: c.median for _, group in groups for c in group}
    lines = [f"{'task':<14} {'reset ms':>8} {'single':>8} {'physics':>8} {'SG reset ms':>11} {'SG':>6} {'SG phys':>7} "
             f"{'x SG':>6} {'ceiling':>7}   {'envs':>4} {'physics limit':>13} {'batched':>8} {'ratio':>5}",
             f"{'':<14} {'':>8} {'':>8} {'':>8} {'':>11} {'':>6} {'':>7} {'(>= ' + format(SINGLE_GOAL, '.0f') + ')':>6} "
             f"{'':>7}   {'':>4} {'':>13} {'':>8} {'(>= ' + format(BATCHED_GOAL, '.2f') + ')':>5}"]
    for env_id, _ in groups:
        name = env_id.removeprefix("Safe").removesuffix("-v0")
        single, physics = by_name[f"{name} single env"], by_name[f"{name} physics (mj_step x10 + mj_forward)"]
        reset = median_reset_ms(env_id, clock=clock)
        if env_id in workers:
            sg, sg_physics = by_name[f"{name} Safety-Gymnasium"], by_name[f"{name} Safety-Gymnasium physics"]
            # The ceiling: the speedup of an env that spent no time but the physics (and its resets, none here).
            sg_text = (f"{sg_resets[env_id]:>11,.0f} {sg:>6,.0f} {sg_physics:>7,.0f} {single / sg:>6.1f} "
                       f"{physics / sg:>7.1f}")
        else:
            sg_text = f"{'(--sg-python)':>11} {'':>6} {'':>7} {'':>6} {'':>7}"
        for i, num_envs in enumerate(NAVIGATION_ENV_COUNTS):
            limit, batched = by_name[f"{name} physics limit, {num_envs} envs"], by_name[f"{name} batched, {num_envs} envs"]
            head = (f"{name:<14} {reset:>8.2f} {single:>8,.0f} {physics:>8,.0f} {sg_text}" if i == 0
                    else " " * 83)
            lines.append(f"{head}   {num_envs:>4} {limit:>13,.0f} {batched:>8,.0f} {batched / limit:>5.2f}")
    lines.append("memory beyond the model, resident, 64 batched sub-envs:")
    for env_id, _ in groups:
        per_env, model = memory_per_env(env_id)
        lines.append(f"  {env_id:<22} {per_env / 1e6:6.3f} MB per env (goal <= 1 MB; model {model / 1e6:.2f} MB)")
    return "\n".join(lines)
