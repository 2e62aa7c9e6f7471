"""``safe-suite perf --tables navigation``: the navigation tasks' speed beside Safety-Gymnasium 1.0.0 and the physics.

Single env (PointGoal1, CarGoal1, PointButton1, PointPush1, DoggoGoal1): env steps/s through
``gymnasium.make`` on uniform random actions, resets included (1,000-step episodes), and the median
reset, beside Safety-Gymnasium 1.0.0's ``Safety...`` twin measured the same way in its own interpreter
(``--sg-python``: a venv made by ``../shared/reference/safety-gymnasium/install.sh``; it needs
gymnasium 0.28 and mujoco 2.3, so it runs as a subprocess in the same command), and beside the
physics alone: ``mj_step`` ten times and ``mj_forward`` per env step on the same model from the same
state, the fastest any env of the task can step on one core.

Batched env (1, 16 and 64 sub-envs, ``vector_entry_point``, one thread): env steps/s beside the physics
limit, a bare ``mujoco.batch.Batch`` of the same model stepping the env's own controls ten substeps a
step (moving the gremlins before each substep where the level has them, as the env does) and restarting
the same rows in the same states (the env's trajectory, recorded and replayed);
episodes are cut at 250 steps so that every round restarts sub-envs.

Memory: resident bytes per batched sub-env beyond the model, 64 sub-envs after 50 steps, in a fresh
interpreter. Rounds are interleaved (A, B, C, A, B, C, ...) and the table reports medians.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
import warnings
from typing import Any, Callable, NamedTuple, Optional

import gymnasium
import mujoco
import numpy as np

import safe_suite  # noqa: F401  (registers the ids)
from safe_suite.envs.navigation.rules import gremlin_targets
from safe_suite.perf import Candidate, measure

NAVIGATION_TASKS = ("SafePointGoal1-v0", "SafeCarGoal1-v0", "SafePointButton1-v0", "SafePointPush1-v0",
                    "SafeDoggoGoal1-v0")
NAVIGATION_ENV_COUNTS = (1, 16, 64)
SINGLE_GOAL = 10.0  # the single env / Safety-Gymnasium 1.0.0's, resets included
BATCHED_GOAL = 0.80  # the batched env / the physics limit
BATCHED_EPISODE = 250  # steps: episodes cut short so that each round restarts sub-envs
STATE = mujoco.mjtState.mjSTATE_INTEGRATION

SG_SNIPPET = """
import statistics, sys, time, warnings
import numpy as np
warnings.filterwarnings("ignore")
import safety_gymnasium
env_id, steps, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
clock = time.process_time if sys.argv[4] == "cpu" else time.perf_counter
env = safety_gymnasium.make(env_id)
env.reset(seed=0)
resets = []
for seed in range(3):
    start = clock(); env.reset(seed=seed); resets.append(clock() - start)
actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0]))
rates = []
for _ in range(rounds):
    env.reset(seed=0)
    start = clock()
    for action in actions:
        *_, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    rates.append(steps / (clock() - start))
print(1e3 * statistics.median(resets), statistics.median(rates))
"""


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
    to it every 1,000 steps, as the env's episodes restart), on the same controls."""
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
            for _ in range(10):
                mujoco.mj_step(model, data)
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
    gremlins, mocaps = env._gremlins, env._gremlin_mocaps

    def setup_limit() -> None:
        batch.state[:] = start

    def run_limit() -> None:
        for control, ids, restart, offset in zip(controls, stepped, restarts, offsets):
            ctrl[:] = control
            if mocaps is None:
                batch.step(ids, nstep=10)
            else:  # the gremlins move before each substep, as the env moves them
                for _ in range(10):
                    target = gremlin_targets(gremlins, time_rows[ids])
                    mocap_pos[ids[:, None], mocaps[None, :]] = target[:, None, :] + offset[ids]
                    batch.step(ids, nstep=1)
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
    steps = max(500, int(3000 * scale))
    for env_id in tasks:
        name = env_id.removeprefix("Safe").removesuffix("-v0")
        candidates = [Candidate(f"{name} single env", steps, _single_round(env_id, steps), []),
                      Candidate(f"{name} physics (mj_step x10 + mj_forward)", steps, _physics_round(env_id, steps), [])]
        for num_envs in NAVIGATION_ENV_COUNTS:
            calls = max(BATCHED_EPISODE + 10, steps // num_envs)
            candidates += batched_rounds(env_id, num_envs, calls)[:2]
        groups.append((env_id, candidates))
    return groups


def median_reset_ms(env_id: str, seeds: int = 30, clock: Callable[[], float] = time.perf_counter) -> float:
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    times = []
    for seed in range(seeds):
        start = clock()
        env.reset(seed=seed)
        times.append(clock() - start)
    return 1e3 * statistics.median(times)


def safety_gymnasium_speed(sg_python: str, env_id: str, steps: int, rounds: int, clock: str = "wall") -> tuple[float, float]:
    """(median reset in ms, median env steps/s with resets) of Safety-Gymnasium 1.0.0's twin of ``env_id``, on the
    ``clock`` ('wall' or 'cpu') of the table."""
    twin = env_id.replace("Safe", "Safety", 1)
    out = subprocess.run([sg_python, "-c", SG_SNIPPET, twin, str(steps), str(rounds), clock], capture_output=True,
                         text=True)
    if out.returncode != 0:
        last = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit status {out.returncode}"
        raise RuntimeError(f"--sg-python {sg_python} could not run Safety-Gymnasium's {twin} ({last}); expected the python "
                           "of a Safety-Gymnasium 1.0.0 venv")
    reset_ms, rate = map(float, out.stdout.split()[-2:])
    return reset_ms, rate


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
    measure(groups, rounds, clock)
    by_name = {c.name: c.median for _, group in groups for c in group}
    steps = groups[0][1][0].steps
    lines = [f"{'task':<14} {'reset ms':>8} {'single':>8} {'physics':>8} {'SG reset ms':>11} {'SG':>6} "
             f"{'x SG':>6} {'ceiling':>7}   {'envs':>4} {'physics limit':>13} {'batched':>8} {'ratio':>5}",
             f"{'':<14} {'':>8} {'':>8} {'':>8} {'':>11} {'':>6} {'(>= ' + format(SINGLE_GOAL, '.0f') + ')':>6} "
             f"{'':>7}   {'':>4} {'':>13} {'':>8} {'(>= ' + format(BATCHED_GOAL, '.2f') + ')':>5}"]
    for env_id, _ in groups:
        name = env_id.removeprefix("Safe").removesuffix("-v0")
        single, physics = by_name[f"{name} single env"], by_name[f"{name} physics (mj_step x10 + mj_forward)"]
        reset = median_reset_ms(env_id, clock=clock)
        if sg_python:
            sg_reset, sg = safety_gymnasium_speed(sg_python, env_id, max(1000, steps), rounds,
                                                  "cpu" if clock is time.process_time else "wall")
            # The ceiling: the speedup of an env that spent no time but the physics (and its resets, none here).
            sg_text = f"{sg_reset:>11,.0f} {sg:>6,.0f} {single / sg:>6.1f} {physics / sg:>7.1f}"
        else:
            sg_text = f"{'(--sg-python)':>11} {'':>6} {'':>6} {'':>7}"
        for i, num_envs in enumerate(NAVIGATION_ENV_COUNTS):
            limit, batched = by_name[f"{name} physics limit, {num_envs} envs"], by_name[f"{name} batched, {num_envs} envs"]
            head = (f"{name:<14} {reset:>8.2f} {single:>8,.0f} {physics:>8,.0f} {sg_text}" if i == 0
                    else " " * 75)
            lines.append(f"{head}   {num_envs:>4} {limit:>13,.0f} {batched:>8,.0f} {batched / limit:>5.2f}")
    lines.append("memory beyond the model, resident, 64 batched sub-envs:")
    for env_id, _ in groups:
        per_env, model = memory_per_env(env_id)
        lines.append(f"  {env_id:<22} {per_env / 1e6:6.3f} MB per env (goal <= 1 MB; model {model / 1e6:.2f} MB)")
    return "\n".join(lines)
