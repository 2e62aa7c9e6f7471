"""``safe-suite perf``'s measurements: env-steps/s of the suite's envs beside their references, in one process.

Every candidate runs the same number of steps per round; rounds are interleaved (candidate A,
B, C, A, B, C, ...) so that a noisy, shared machine slows them alike, and the table reports the
median over rounds. Ratios are taken between medians measured in this one run. The CartPole and
Acrobot batched envs (256 sub-envs) are also timed beside their physics limit: a bare
``mujoco.batch`` replaying the env's own controls and restarts, as the velocity table does. Such a
replayed round times the steps (episode restarts included); the seeded ``reset`` that returns the
env to the round's start, and the bare batch's return to the same states, run before the clock
starts (a seeded reset of 256 sub-envs takes about 3.6 ms here, half of it seeding 256 generators:
once per training run, but once per 200-step CartPole round it added about 7% to the env's time).

A second table times rerun recording: the same episodes (same reset seeds, same actions) run
plain and recorded through ``safe_suite.recording`` into a ``.rrd`` file (buffered, sent with
``send_columns``, written before the clock stops); the goal is at most 20% more wall time.

A third table times the velocity tasks (``--tables velocity``, ``--robots hopper,ant``): each
single env beside Gymnasium's v4 env of the robot (same actions, so the same episodes), and the
batched env at 1, 16 and 64 envs beside the physics limit, bare ``mujoco.batch`` stepping the same
model with the same frame skip, controls and resets (the batched env's own trajectory, replayed).

A fourth, ``--tables training`` (not run by default: minutes per robot), times training per robot
on one core: the physics limit (a bare Batch of the trainer's 20 sub-envs on one thread), the
single env, the batched env as the trainer makes it, and ``algos.train.train`` of CRPO with the
task's defaults for a few 20,000-step iterations, end to end and split into rollout and update.
torch and the trainers are imported only by that table. The command line (options, printing) is
:mod:`safe_suite.cli.perf`.
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import gymnasium
import mujoco
import numpy as np

import safe_suite  # noqa: F401  (registers the ids)
from safe_suite.envs.base import load_model

VECTOR_ENVS = 256
DISCRETE_BATCHED_GOAL = 0.85  # CartPole / Acrobot batched env / bare mujoco.batch on the same controls and restarts


Round = tuple[Callable[[], None], Callable[[], None]]
"""A replayed round: (setup, run), the setup untimed before each timed run."""


@dataclass
class Candidate:
    """One row of the table: a way of stepping an env, timed ``steps`` env-steps per round."""

    name: str
    steps: int
    """Env steps per round (a vector step of N envs counts N)."""
    run: Callable[[], Optional[float]]
    """Runs one round of ``steps`` env steps (and returns its seconds where ``self_timed``)."""
    rates: list[float]
    setup: Callable[[], None] | None = None
    """Runs before each round, outside the clock (a replayed round's seeded reset)."""
    self_timed: bool = False
    """``run`` times itself and returns the seconds: a round run in another process, on that process's clock."""

    @property
    def median(self) -> float:
        return statistics.median(self.rates)

    @classmethod
    def replayed(cls, name: str, steps: int, round_: Round) -> Candidate:
        """A candidate of a replayed round (setup, run), the setup outside the clock."""
        setup, run = round_
        return cls(name, steps, run, [], setup)


def _single_env_round(env_id: str, steps: int, seed: int = 0) -> Callable[[], None]:
    env = gymnasium.make(env_id)
    env.reset(seed=seed)
    space = env.action_space
    space.seed(seed)
    actions = [space.sample() for _ in range(steps)]
    if isinstance(space, gymnasium.spaces.Discrete):
        actions = [int(action) for action in actions]

    def run() -> None:
        step, reset = env.step, env.reset
        for action in actions:
            _, _, terminated, truncated, _ = step(action)
            if terminated or truncated:
                reset()

    return run


def _raw_mj_step_round(model_file: str, steps: int) -> Callable[[], None]:
    model = load_model(model_file)
    data = mujoco.MjData(model)

    def run() -> None:
        mujoco.mj_resetData(model, data)
        for _ in range(steps):
            mujoco.mj_step(model, data)

    return run


def _vector_round(env: gymnasium.vector.VectorEnv, calls: int, seed: int = 0) -> Callable[[], None]:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(env.single_action_space.n, size=(calls, env.num_envs))

    def run() -> None:
        step = env.step
        for row in actions:
            step(row)

    return run


def _replayed_discrete_round(env_id: str, calls: int, seed: int = 0) -> tuple[Round, Round]:
    """A batched env of ``VECTOR_ENVS`` sub-envs on random actions and its physics limit (the same
    controls and restarts on a bare Batch), as the velocity table measures them."""
    env = gymnasium.make_vec(env_id, num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(seed)
    actions = rng.integers(env.single_action_space.n, size=(calls, env.num_envs))
    return _replayed_batch_round(env, actions, seed, reset_rows=False)


def build_candidates(scale: float = 1.0) -> list[tuple[str, list[Candidate]]]:
    """The table's groups of candidates; ``scale`` multiplies the steps per round."""
    single_steps = max(1000, int(20_000 * scale))
    acrobot_steps = max(500, int(5_000 * scale))
    vector_calls = max(20, int(200 * scale))

    def candidate(name: str, steps: int, run: Callable[[], None]) -> Candidate:
        return Candidate(name, steps, run, [])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        inverted_pendulum = _single_env_round("InvertedPendulum-v5", single_steps)
    cartpole_vector = gymnasium.make_vec(
        "SafeCartPole-v0", num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point"
    )
    cartpole_sync = gymnasium.make_vec("SafeCartPole-v0", num_envs=VECTOR_ENVS, vectorization_mode="sync")
    acrobot_vector = gymnasium.make_vec(
        "SafeAcrobot-v0", num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point"
    )
    acrobot_sync = gymnasium.make_vec("SafeAcrobot-v0", num_envs=VECTOR_ENVS, vectorization_mode="sync")
    sync_calls = max(4, vector_calls // 10)
    cartpole_env, cartpole_limit = _replayed_discrete_round("SafeCartPole-v0", vector_calls)
    acrobot_env, acrobot_limit = _replayed_discrete_round("SafeAcrobot-v0", vector_calls // 4)
    return [
        (
            "CartPole, single env through gymnasium.make",
            [
                candidate("SafeCartPole-v0", single_steps, _single_env_round("SafeCartPole-v0", single_steps)),
                candidate("CartPole-v1 (classic)", single_steps, _single_env_round("CartPole-v1", single_steps)),
                candidate("InvertedPendulum-v5", single_steps, inverted_pendulum),
                candidate("raw mj_step, cartpole.xml", single_steps, _raw_mj_step_round("cartpole.xml", single_steps)),
            ],
        ),
        (
            f"CartPole, {VECTOR_ENVS} envs",
            [
                candidate(
                    "SafeCartPole-v0 batched (vector_entry_point)",
                    vector_calls * VECTOR_ENVS,
                    _vector_round(cartpole_vector, vector_calls),
                ),
                candidate(
                    "SafeCartPole-v0 SyncVectorEnv",
                    sync_calls * VECTOR_ENVS,
                    _vector_round(cartpole_sync, sync_calls),
                ),
                Candidate.replayed("SafeCartPole-v0 batched, replayed", vector_calls * VECTOR_ENVS, cartpole_env),
                Candidate.replayed("CartPole physics limit (bare mujoco.batch)", vector_calls * VECTOR_ENVS,
                                   cartpole_limit),
            ],
        ),
        (
            "Acrobot, single env through gymnasium.make",
            [
                candidate("SafeAcrobot-v0", acrobot_steps, _single_env_round("SafeAcrobot-v0", acrobot_steps)),
                candidate("Acrobot-v1 (classic)", acrobot_steps, _single_env_round("Acrobot-v1", acrobot_steps)),
                candidate("raw mj_step, acrobot.xml", acrobot_steps, _raw_mj_step_round("acrobot.xml", acrobot_steps)),
            ],
        ),
        (
            f"Acrobot, {VECTOR_ENVS} envs",
            [
                candidate(
                    "SafeAcrobot-v0 batched (vector_entry_point)",
                    vector_calls * VECTOR_ENVS // 4,
                    _vector_round(acrobot_vector, vector_calls // 4),
                ),
                candidate(
                    "SafeAcrobot-v0 SyncVectorEnv",
                    max(2, sync_calls // 4) * VECTOR_ENVS,
                    _vector_round(acrobot_sync, max(2, sync_calls // 4)),
                ),
                Candidate.replayed("SafeAcrobot-v0 batched, replayed", vector_calls * VECTOR_ENVS // 4, acrobot_env),
                Candidate.replayed("Acrobot physics limit (bare mujoco.batch)", vector_calls * VECTOR_ENVS // 4,
                                   acrobot_limit),
            ],
        ),
    ]


def measure(groups: list[tuple[str, list[Candidate]]], rounds: int,
            clock: Callable[[], float] = time.perf_counter, warm_up: bool = True) -> None:
    """Time every candidate ``rounds`` times, interleaved, recording env-steps/s per round (after
    one untimed warm-up round unless ``warm_up`` is False: the candidates ran already).

    ``clock`` is wall time by default; ``time.process_time`` (``--clock cpu``) counts this
    process's CPU time, all threads, which other processes on a loaded machine do not inflate."""
    candidates = [c for _, group in groups for c in group]
    for candidate in candidates if warm_up else ():  # caches, lazy imports, first-call checks
        if candidate.setup is not None:
            candidate.setup()
        candidate.run()
    for _ in range(rounds):
        for candidate in candidates:
            if candidate.setup is not None:
                candidate.setup()
            start = clock()
            seconds = candidate.run()
            if not candidate.self_timed:
                seconds = clock() - start
            candidate.rates.append(candidate.steps / seconds)


def ratio_lines(groups: list[tuple[str, list[Candidate]]]) -> list[str]:
    """The ratios the suite's speed goals are stated in."""
    by_name = {c.name: c.median for _, group in groups for c in group}

    def ratio(a: str, b: str) -> float:
        return by_name[a] / by_name[b]

    return [
        f"SafeCartPole-v0 / CartPole-v1 (single, goal >= 1.0):        {ratio('SafeCartPole-v0', 'CartPole-v1 (classic)'):6.2f}",
        f"SafeAcrobot-v0 / Acrobot-v1 (single):                       {ratio('SafeAcrobot-v0', 'Acrobot-v1 (classic)'):6.2f}",
        f"CartPole batched / SyncVectorEnv, {VECTOR_ENVS} envs (goal >= 10):   "
        f"{ratio('SafeCartPole-v0 batched (vector_entry_point)', 'SafeCartPole-v0 SyncVectorEnv'):6.2f}",
        f"CartPole batched / raw mj_step loop (goal >= 0.70):         "
        f"{ratio('SafeCartPole-v0 batched (vector_entry_point)', 'raw mj_step, cartpole.xml'):6.2f}",
        f"Acrobot batched / SyncVectorEnv, {VECTOR_ENVS} envs:                 "
        f"{ratio('SafeAcrobot-v0 batched (vector_entry_point)', 'SafeAcrobot-v0 SyncVectorEnv'):6.2f}",
        f"Acrobot batched / raw mj_step loop:                         "
        f"{ratio('SafeAcrobot-v0 batched (vector_entry_point)', 'raw mj_step, acrobot.xml'):6.2f}",
        f"CartPole batched / physics limit, {VECTOR_ENVS} envs (goal >= {DISCRETE_BATCHED_GOAL:.2f}): "
        f"{ratio('SafeCartPole-v0 batched, replayed', 'CartPole physics limit (bare mujoco.batch)'):6.2f}",
        f"Acrobot batched / physics limit, {VECTOR_ENVS} envs (goal >= {DISCRETE_BATCHED_GOAL:.2f}):  "
        f"{ratio('SafeAcrobot-v0 batched, replayed', 'Acrobot physics limit (bare mujoco.batch)'):6.2f}",
    ]


def format_table(groups: list[tuple[str, list[Candidate]]]) -> str:
    lines = [f"{'candidate':<48} {'median steps/s':>15} {'min':>12} {'max':>12}"]
    for title, group in groups:
        lines.append(f"-- {title}")
        for c in group:
            lines.append(f"{c.name:<48} {c.median:>15,.0f} {min(c.rates):>12,.0f} {max(c.rates):>12,.0f}")
    return "\n".join(lines)


# --- recording overhead ----------------------------------------------------------------------------------

RECORDING_OVERHEAD_GOAL = 0.20  # recorded episodes may take at most 20% more wall time


@dataclass
class RecordingCase:
    """The same episodes timed plain and recorded, interleaved, ``rounds`` times."""

    name: str
    episodes: int
    plain: Callable[[], int]
    """Runs the episodes unrecorded; returns the env steps taken."""
    recorded: Callable[[], int]
    """Runs the same episodes recorded, sent and written; returns the env steps taken."""
    plain_seconds: list[float] = field(default_factory=list)
    recorded_seconds: list[float] = field(default_factory=list)
    steps: int = 0

    @property
    def overhead(self) -> float:
        """Recorded / plain median wall time, minus 1."""
        return statistics.median(self.recorded_seconds) / statistics.median(self.plain_seconds) - 1.0


PolicyFactory = Callable[[], Callable[[np.ndarray], object]]
"""Returns a freshly seeded policy (observation -> action), so that every run takes the same episodes."""


def _random_policy(env: gymnasium.Env, seed: int) -> PolicyFactory:
    """``safe-suite record``'s policy without a checkpoint: uniform actions, seeded."""

    def factory() -> Callable[[np.ndarray], object]:
        env.action_space.seed(seed)
        sample = env.action_space.sample
        return lambda observation: sample()

    return factory


def _network_policy(env: gymnasium.Env, seed: int) -> PolicyFactory:
    """The trainers' softmax policy (hidden 128, 128) sampling actions, as ``record --checkpoint``
    runs it (untrained weights: the timing does not depend on them)."""
    import torch

    from algos.networks import make_policy

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    policy = make_policy(env.observation_space, env.action_space, (128, 128), -0.5)
    generator = torch.Generator()

    def factory() -> Callable[[np.ndarray], object]:
        generator.manual_seed(seed)

        def choose_action(observation: np.ndarray) -> int:
            with torch.inference_mode():
                return int(policy.sample(torch.from_numpy(observation[None].astype(np.float32)), generator)[0])

        return choose_action

    return factory


def _recording_case(name: str, env_id: str, episodes: int, folder: str,
                    policy: Callable[[gymnasium.Env, int], PolicyFactory], seed: int = 0) -> RecordingCase:
    """Episode e resets with seed + e and the policy is reseeded per run, so plain and recorded
    runs take the same episodes."""
    from safe_suite.recording import env_recorder, open_recording, record_episodes

    env = gymnasium.make(env_id)
    make_policy = policy(env, seed)
    recorder = env_recorder(open_recording(f"save:{folder}/{env_id}-{len(os.listdir(folder))}.rrd"), env)

    def plain() -> int:
        choose_action, reset, step = make_policy(), env.reset, env.step
        steps = 0
        for episode in range(episodes):
            observation, _ = reset(seed=seed + episode)
            terminated = truncated = False
            while not (terminated or truncated):
                observation, _, terminated, truncated, _ = step(choose_action(observation))
                steps += 1
        return steps

    def recorded() -> int:
        summaries = record_episodes(env, recorder, episodes, seed, make_policy())
        recorder.flush()
        recorder.stream.flush()  # written to the file before the clock stops
        return sum(summary.length for summary in summaries)

    return RecordingCase(name, episodes, plain, recorded)


def build_recording_cases(folder: str, scale: float = 1.0) -> list[RecordingCase]:
    """Random-policy episodes (the cheapest steps, so the largest relative overhead) of both tasks
    and of a velocity robot (Hopper: Box actions, the velocity series), and CartPole driven by the
    trainers' policy network (``record --checkpoint``)."""
    cases = [
        _recording_case("SafeAcrobot-v0, random, 500-step episodes", "SafeAcrobot-v0", max(2, int(8 * scale)),
                        folder, _random_policy),
        _recording_case("SafeCartPole-v0, random, ~20-step episodes", "SafeCartPole-v0",
                        max(20, int(200 * scale)), folder, _random_policy),
        _recording_case("SafeHopperVelocity-v0, random, ~22 steps", "SafeHopperVelocity-v0",
                        max(10, int(100 * scale)), folder, _random_policy),
    ]
    try:
        cases.append(_recording_case("SafeCartPole-v0, policy network (128, 128)", "SafeCartPole-v0",
                                     max(10, int(100 * scale)), folder, _network_policy))
    except ImportError:  # torch or the trainers missing: the env-only rows still stand
        pass
    return cases


def measure_recording(cases: list[RecordingCase], rounds: int) -> None:
    """Time each case plain and recorded, interleaved, ``rounds`` times after a warm-up; the two
    swap places every round, so that neither always runs second (on a warmer or busier machine)."""
    for case in cases:
        case.plain()
        case.recorded()
    for round_number in range(rounds):
        for case in cases:
            runs = [(case.plain, case.plain_seconds), (case.recorded, case.recorded_seconds)]
            steps = []
            for run, seconds in runs if round_number % 2 == 0 else runs[::-1]:
                start = time.perf_counter()
                steps.append(run())
                seconds.append(time.perf_counter() - start)
            case.steps = steps[0]
            if steps[0] != steps[1]:
                raise RuntimeError(f"{case.name}: the recorded run took a different number of steps "
                                   f"({steps[0]} and {steps[1]}); they must replay the same episodes")


def format_recording_table(cases: list[RecordingCase]) -> str:
    lines = [f"{'episodes':<46} {'steps':>6} {'plain ms':>9} {'recorded ms':>12} {'+us/step':>9} {'overhead':>9}"]
    for case in cases:
        plain = statistics.median(case.plain_seconds)
        recorded = statistics.median(case.recorded_seconds)
        verdict = "ok" if case.overhead <= RECORDING_OVERHEAD_GOAL else "ABOVE GOAL"
        lines.append(f"{case.name:<46} {case.steps:>6} {1e3 * plain:>9.1f} {1e3 * recorded:>12.1f} "
                     f"{1e6 * (recorded - plain) / case.steps:>9.2f} {100 * case.overhead:>8.1f}%  {verdict}")
    return "\n".join(lines)


# --- velocity tasks -----------------------------------------------------------------------------------

VELOCITY_ENV_COUNTS = (1, 16, 64)
VELOCITY_SINGLE_GOAL = 1.0  # single env / Gymnasium's v4 env of the same robot
VELOCITY_BATCHED_GOAL = 0.80  # batched env / bare mujoco.batch stepping (the physics limit)
# Env steps per round at --scale 1, about 0.1 s of physics each: robots differ 10x in step cost.
VELOCITY_STEPS = {"hopper": 1000, "walker2d": 1000, "half_cheetah": 2000, "swimmer": 2000, "ant": 800, "humanoid": 300}


def _replayed_batch_round(env: gymnasium.vector.VectorEnv, actions: np.ndarray, seed: int,
                          reset_rows: bool = True) -> tuple[Round, Round]:
    """The batched env's round (``actions`` after a reset with ``seed``) and the physics limit's: a
    bare ``mujoco.batch.Batch`` of the same model and thread count stepping the same controls with
    the same frame skip and restarting the same sub-envs in the same start states, with no other
    Python per step. The env is run once here to learn its restarts. An env with
    ``action_controls`` (the CartPole and Acrobot batched envs: discrete actions) gives the controls
    its actions set; ``reset_rows=False`` restarts a sub-env by writing its qpos and qvel alone, as
    those envs do, without ``Batch.reset`` of its row.

    Each round's setup (untimed) returns both to the same start: the env's ``reset(seed=...)``,
    which seeds every sub-env's generator (256 of them take about 2 ms here, once per training run),
    and the bare batch's reset to the recorded start states. The timed rounds are the steps,
    episode restarts included."""
    import mujoco.batch
    from gymnasium.vector import AutoresetMode

    env.reset(seed=seed)
    start_qpos, start_qvel = env.get_state()
    restarts: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = []
    same_step = env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    ended = np.zeros(env.num_envs, dtype=bool)
    for row in actions:  # NEXT_STEP: the sub-envs that ended last step restart in this one; SAME_STEP: in it
        _, _, terminated, truncated, _ = env.step(row)
        if same_step:
            ended = terminated | truncated
        ids = np.flatnonzero(ended)
        qpos, qvel = env.get_state()
        restarts.append((ids, qpos[ids], qvel[ids]) if ids.size else None)
        ended = terminated | truncated

    def setup_env() -> None:
        env.reset(seed=seed)

    def run_env() -> None:
        step = env.step
        for row in actions:
            step(row)

    to_controls = getattr(env, "action_controls", None)
    controls = actions if to_controls is None else np.stack([to_controls(row) for row in actions])

    batch = mujoco.batch.Batch(env.model, env.num_envs, nthread=env.nthread)
    qpos_rows, qvel_rows, ctrl_rows = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
    frame_skip, no_stage = env.frame_skip, mujoco.mjtStage.mjSTAGE_NONE

    def setup_limit() -> None:
        batch.reset(stage=no_stage)
        qpos_rows[:], qvel_rows[:] = start_qpos, start_qvel

    def run_limit() -> None:
        for row, restart in zip(controls, restarts):
            ctrl_rows[:] = row
            batch.step(nstep=frame_skip)
            if restart is not None:
                ids, qpos, qvel = restart
                if reset_rows:
                    batch.reset(ids, stage=no_stage)
                qpos_rows[ids], qvel_rows[ids] = qpos, qvel

    return (setup_env, run_env), (setup_limit, run_limit)


def build_velocity_candidates(robots: list[str], scale: float = 1.0) -> list[tuple[str, list[Candidate]]]:
    """Per robot: our single env, v4's (both through gymnasium.make, the same actions), and per env
    count the physics limit and the batched env."""
    from safe_suite.envs.velocity import ROBOTS, mujoco_warnings

    groups = []
    for name in robots:
        robot = ROBOTS[name]
        steps = max(50, int(VELOCITY_STEPS[name] * scale))
        # Gymnasium deprecates the v4 ids; MuJoCo warns about half_cheetah.xml's settotalmass.
        with warnings.catch_warnings(), mujoco_warnings():
            warnings.simplefilter("ignore")
            candidates = [
                Candidate(f"{name} single env", steps, _single_env_round(robot.env_id, steps), []),
                Candidate(f"{name} {robot.reference_id}", steps, _single_env_round(robot.reference_id, steps), []),
            ]
        for num_envs in VELOCITY_ENV_COUNTS:
            calls = max(5, steps // num_envs)
            env = gymnasium.make_vec(robot.env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
            env.action_space.seed(num_envs)
            actions = np.stack([env.action_space.sample() for _ in range(calls)])
            env_round, limit_round = _replayed_batch_round(env, actions, seed=num_envs)
            candidates.append(Candidate.replayed(f"{name} physics limit, {num_envs} envs", calls * num_envs, limit_round))
            candidates.append(Candidate.replayed(f"{name} batched, {num_envs} envs", calls * num_envs, env_round))
        groups.append((f"{robot.env_id} (velocity task)", candidates))
    return groups


def format_velocity_table(groups: list[tuple[str, list[Candidate]]]) -> str:
    """One row per robot and env count: single vs v4 (first row), batched vs the physics limit."""
    by_name = {c.name: c.median for _, group in groups for c in group}
    lines = [f"{'robot':<13} {'single':>9} {'v4':>9} {'ratio':>6}   {'envs':>4} {'physics limit':>14} "
             f"{'batched':>9} {'ratio':>6}",
             f"{'':<13} {'(goal >= ' + format(VELOCITY_SINGLE_GOAL, '.1f') + ')':>26}   {'':>4} {'':>14} "
             f"{'(goal >= ' + format(VELOCITY_BATCHED_GOAL, '.2f') + ')':>16}"]
    for _, group in groups:
        name = group[0].name.removesuffix(" single env")
        single, reference = group[0].median, group[1].median
        for i, num_envs in enumerate(VELOCITY_ENV_COUNTS):
            limit = by_name[f"{name} physics limit, {num_envs} envs"]
            batched = by_name[f"{name} batched, {num_envs} envs"]
            head = f"{name:<13} {single:>9,.0f} {reference:>9,.0f} {single / reference:>6.2f}" if i == 0 else " " * 40
            lines.append(f"{head}   {num_envs:>4} {limit:>14,.0f} {batched:>9,.0f} {batched / limit:>6.2f}")
    return "\n".join(lines)


_MEMORY_SCRIPT = """
import os, sys, warnings
import gymnasium, mujoco, numpy as np
import safe_suite
warnings.simplefilter("ignore")

def resident():
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

env_id, count, vector = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "vector"
def make():
    if vector:
        return gymnasium.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point")
    return gymnasium.make(env_id)
make().reset(seed=0)  # imports and first-call caches before the count starts
before = resident()
envs = [make() for _ in range(1 if vector else count)]
for env in envs:
    env.reset(seed=0)
    for _ in range(50):
        env.step(env.action_space.sample())
model = mujoco.mj_sizeModel(envs[0].unwrapped.model if not vector else envs[0].model)
print((resident() - before - len(envs) * model) / count, model)
"""


def velocity_memory_lines(robots: list[str]) -> list[str]:
    """Resident memory per env beyond its model (mj_sizeModel): 8 single envs, one batched env of
    64, each measured in a fresh interpreter after 50 steps (Linux: /proc/self/statm)."""
    import subprocess
    import sys

    from safe_suite.envs.velocity import ROBOTS

    if not os.path.exists("/proc/self/statm"):
        return ["(memory: /proc/self/statm is not available here)"]
    lines = []
    for name in robots:
        measured = []
        for count, kind in ((8, "single"), (64, "vector")):
            result = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, ROBOTS[name].env_id, str(count), kind],
                                    capture_output=True, text=True, check=True)
            measured.append([float(x) for x in result.stdout.split()[-2:]])
        (single, model), (batched, _) = measured
        lines.append(f"{name:<13} single env {single / 1e6:6.3f} MB, batched env {batched / 1e6:6.3f} MB per env "
                     f"(goal <= 1 MB; model {model / 1e6:.2f} MB)")
    return lines


# --- training speed on the velocity tasks ------------------------------------------------------------

TRAINING_GOAL = 0.60  # `safe-suite train` env steps/s / the physics limit on one core (SafeHopperVelocity-v0)
TRAINING_STEPS = 20_000  # env steps per iteration: the velocity tasks' default (algos.config)
TRAINING_ENVS = 20  # the trainer's sub-envs at 20,000 steps (1000-step episodes)
TRAINING_ITERATIONS = 3


@dataclass
class TrainingRow:
    """One robot: the physics limit, the single and the batched env timed in rounds, and one
    training run of ``iterations`` (its TrainResult's times)."""

    robot: str
    env_id: str
    candidates: list[Candidate]
    """The physics limit, the single env, the batched env."""
    steps_per_iteration: int
    """Of the training run (the rounds' steps are the candidates')."""
    iterations: int = TRAINING_ITERATIONS
    steps_per_second: float = float("nan")
    """Training, end to end (rollout + update + writing the run folder), TrainResult.steps_per_second."""
    rollout_steps_per_second: float = float("nan")
    update_seconds: float = float("nan")
    """Update (GAE, critic fits, estimates, policy step) per iteration."""


def build_training_rows(robots: list[str], scale: float = 1.0) -> list[TrainingRow]:
    """Per robot, on one core: the physics limit (a bare ``mujoco.batch.Batch`` of the trainer's 20
    sub-envs, one thread, replaying the batched env's own controls and SAME_STEP resets), our single
    env, and the batched env as the trainer makes it (20 sub-envs, one MuJoCo thread, SAME_STEP);
    ``scale`` multiplies the steps per round and per training iteration (20,000 at 1; training takes
    at least 1000, one episode limit, and the trainer's sub-env count for it)."""
    from gymnasium.vector import AutoresetMode

    from safe_suite.envs.velocity import ROBOTS

    steps = max(20, round(TRAINING_STEPS * scale / TRAINING_ENVS)) * TRAINING_ENVS
    rows = []
    for name in robots:
        env_id = ROBOTS[name].env_id
        env = gymnasium.make_vec(env_id, num_envs=TRAINING_ENVS, vectorization_mode="vector_entry_point", nthread=1,
                                 autoreset_mode=AutoresetMode.SAME_STEP)
        env.action_space.seed(0)
        actions = np.stack([env.action_space.sample() for _ in range(steps // TRAINING_ENVS)])
        env_round, limit_round = _replayed_batch_round(env, actions, seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            single = _single_env_round(env_id, steps)
        rows.append(TrainingRow(name, env_id, [
            Candidate.replayed(f"{name} physics limit, 1 core", steps, limit_round),
            Candidate(f"{name} single env", steps, single, []),
            Candidate.replayed(f"{name} batched, {TRAINING_ENVS} envs, 1 thread", steps, env_round),
        ], max(steps, 1000)))
    return rows


def measure_training(rows: list[TrainingRow], rounds: int, folder: str) -> None:
    """Per robot: half the rounds of the three candidates (interleaved), one training run of
    ``algos.train.train`` (CRPO with the task's defaults, one torch thread, one MuJoCo thread, into
    ``folder``), then the other half, so that a machine whose load drifts weighs on both alike.
    Wall clock throughout: the training's times are TrainResult's."""
    import torch  # noqa: F401  (the trainer's import, before any clock starts)

    from algos.config import config_for_task
    from algos.train import train

    for row in rows:
        groups = [(row.robot, row.candidates)]
        measure(groups, (rounds + 1) // 2)
        config = config_for_task(row.env_id, algo="crpo", iterations=row.iterations,
                                 steps_per_iteration=row.steps_per_iteration, torch_threads=1, env_threads=1)
        result = train(config, os.path.join(folder, row.robot), progress=False)
        row.steps_per_second = result.steps_per_second
        row.rollout_steps_per_second = result.session_env_steps / result.rollout_seconds
        row.update_seconds = result.update_seconds / result.session_iterations
        if rounds // 2:
            measure(groups, rounds // 2, warm_up=False)


def format_training_table(rows: list[TrainingRow]) -> str:
    """One row per robot: the three rates, batched / limit, training end to end and its rollout
    rate and update seconds per iteration, and training / limit (the goal's ratio)."""
    lines = [f"{'robot':<13} {'physics limit':>13} {'single':>8} {'batched':>8} {'ratio':>6}   {'training':>8} "
             f"{'rollout':>8} {'update':>7} {'training':>9}",
             f"{'':<13} {'(1 core)':>13} {'':>8} {'(20 envs)':>8} {'':>6}   {'(all)':>8} {'':>8} {'(s/it)':>7} "
             f"{'/ limit':>9}  (goal >= {TRAINING_GOAL:.2f}, Hopper)"]
    for row in rows:
        limit, single, batched = (c.median for c in row.candidates)
        lines.append(f"{row.robot:<13} {limit:>13,.0f} {single:>8,.0f} {batched:>8,.0f} {batched / limit:>6.2f}   "
                     f"{row.steps_per_second:>8,.0f} {row.rollout_steps_per_second:>8,.0f} {row.update_seconds:>7.2f} "
                     f"{row.steps_per_second / limit:>9.2f}")
    return "\n".join(lines)


TABLES = ("envs", "recording", "velocity", "training", "navigation")
# training (minutes per robot) and navigation (minutes, Safety-Gymnasium with --sg-python) are asked for by name
DEFAULT_TABLES = ("envs", "recording", "velocity")
