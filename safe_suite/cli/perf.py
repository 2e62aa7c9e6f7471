"""``safe-suite perf``: the options and the printed tables around :mod:`safe_suite.perf`'s measurements.

:mod:`safe_suite.perf` (mujoco, gymnasium) is imported when the subcommand's options are added,
so ``safe-suite --help`` does not import it.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from typing import Sequence

from safe_suite.cli._common import fail

HELP = "env-steps/s of the suite's envs beside their references"


def _names(text: str, allowed: Sequence[str], option: str) -> list[str]:
    """The comma-separated names of ``text``; ValueError naming ``option`` unless each is one of ``allowed``."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in allowed]
    if not names or unknown:
        raise ValueError(f"{option} {text!r}: expected a comma-separated list of {', '.join(allowed)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``perf``'s options to ``parser``."""
    from safe_suite.perf import DEFAULT_TABLES, TABLES

    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds per candidate (median reported)")
    parser.add_argument("--scale", type=float, default=1.0, help="multiplies the steps per round")
    parser.add_argument("--tables", default=",".join(DEFAULT_TABLES),
                        help=f"comma-separated tables to measure, of {', '.join(TABLES)} (default: "
                             f"{', '.join(DEFAULT_TABLES)}; training, a few minutes per robot, and navigation, "
                             "a few minutes, only when named)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="clock of the envs and velocity tables (training: always wall). wall: elapsed time "
                             "(default); cpu: the process's CPU time, all threads, steadier on a loaded machine "
                             "(for a multi-threaded batch it counts work, not elapsed time)")
    parser.add_argument("--robots", default=None,
                        help="comma-separated robots of the velocity and training tables (default: all six, and the "
                             "training table's PointGoal1 row), e.g. hopper,half_cheetah")
    parser.add_argument("--sg-python", default=None,
                        help="the navigation table: python of a Safety-Gymnasium 1.0.0 venv (made by "
                             "../shared/reference/safety-gymnasium/install.sh), measured side by side as a subprocess")


def run(args: argparse.Namespace) -> int:
    """Measure the tables asked for and print them; 0, or 2 for a bad option."""
    import gymnasium
    import mujoco

    from safe_suite.envs.velocity import ROBOTS
    from safe_suite.perf import (
        RECORDING_OVERHEAD_GOAL,
        TABLES,
        TRAINING_ENVS,
        TRAINING_ITERATIONS,
        TRAINING_STEPS,
        build_candidates,
        build_recording_cases,
        build_training_rows,
        build_velocity_candidates,
        format_recording_table,
        format_table,
        format_training_table,
        format_velocity_table,
        measure,
        measure_recording,
        measure_training,
        ratio_lines,
        velocity_memory_lines,
    )

    try:
        tables = _names(args.tables, TABLES, "--tables")
        robots = _names(args.robots, list(ROBOTS), "--robots") if args.robots is not None else list(ROBOTS)
    except ValueError as error:
        return fail("safe-suite perf", str(error))
    if args.rounds < 1 or not args.scale > 0:
        return fail("safe-suite perf", f"--rounds must be >= 1 and --scale > 0, got --rounds {args.rounds} "
                                       f"--scale {args.scale:g}")
    print(f"safe-suite perf: {args.rounds} interleaved rounds, median env-steps/s, {os.cpu_count()} CPUs, "
          f"mujoco {mujoco.__version__}, gymnasium {gymnasium.__version__}")
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    if "envs" in tables:
        groups = build_candidates(args.scale)
        measure(groups, args.rounds, clock)
        print(format_table(groups))
        print()
        print("ratios of medians, measured side by side in this run:")
        for line in ratio_lines(groups):
            print("  " + line)
        print()
    if "recording" in tables:
        print(f"rerun recording overhead (same episodes plain vs recorded to .rrd, median of {args.rounds} "
              f"interleaved rounds; goal <= {100 * RECORDING_OVERHEAD_GOAL:.0f}%):")
        with tempfile.TemporaryDirectory() as folder:
            cases = build_recording_cases(folder, args.scale)
            measure_recording(cases, args.rounds)
            print(format_recording_table(cases))
        print()
    if "velocity" in tables:
        groups = build_velocity_candidates(robots, args.scale)
        measure(groups, args.rounds, clock)
        print(f"velocity tasks: env steps/s ({args.clock} clock), medians of {args.rounds} interleaved rounds "
              "(single: through gymnasium.make, random actions, resets included; batched: vector_entry_point, "
              "NEXT_STEP autoreset, default threads; physics limit: bare mujoco.batch, the same trajectory)")
        print(format_velocity_table(groups))
        print("memory beyond the model, resident:")
        for line in velocity_memory_lines(robots):
            print("  " + line)
        print()
    if "navigation" in tables:
        from safe_suite.perf_navigation import run_navigation_table

        if args.sg_python is not None and not os.path.exists(args.sg_python):
            return fail("safe-suite perf", f"--sg-python {args.sg_python!r} does not exist; expected the python of a "
                                           "Safety-Gymnasium 1.0.0 venv")
        print(f"navigation tasks: env steps/s ({args.clock} clock), medians of {args.rounds} interleaved rounds. single: "
              "through gymnasium.make, random actions, 1,000-step episodes, resets included; physics: mj_step x10 + "
              "mj_forward per step, one core; SG: Safety-Gymnasium 1.0.0 in its venv (a worker per task, its rounds "
              "interleaved with ours, the same clock), the same rounds of whole episodes (a reset each); SG phys: its "
              "physics the same way, mujoco 2.3.3; x SG: single / SG; ceiling: physics / SG, the most any env could gain; "
              "batched: vector_entry_point, one thread, 250-step "
              "episodes; physics limit: bare mujoco.batch, 10 substeps and a forward pass a step (as the physics "
              "column), the env's trajectory replayed")
        try:
            print(run_navigation_table(args.rounds, args.scale, clock, args.sg_python))
        except RuntimeError as error:  # --sg-python is not a Safety-Gymnasium 1.0.0 interpreter
            return fail("safe-suite perf", str(error))
        print()
    if "training" in tables:
        rows = build_training_rows(robots, args.scale)
        if args.robots is None:  # the default table: the six robots and PointGoal1
            from safe_suite.perf_navigation import navigation_training_row

            rows.append(navigation_training_row(scale=args.scale))
        with tempfile.TemporaryDirectory() as folder:
            measure_training(rows, args.rounds, folder)
        steps = rows[0].steps_per_iteration if rows else TRAINING_STEPS
        print(f"training: env steps/s (wall clock), one core: medians of {args.rounds} interleaved rounds of "
              f"{steps:,} steps (physics limit: bare mujoco.batch of {TRAINING_ENVS} sims on one thread replaying the "
              f"batched env's trajectory; single: through gymnasium.make; batched: {TRAINING_ENVS} envs, one thread, "
              f"SAME_STEP), and `safe-suite train` of CRPO with the task's defaults ({steps:,} steps per iteration, "
              f"{TRAINING_ENVS} sub-envs, one torch thread), {TRAINING_ITERATIONS} iterations end to end; rollout: "
              "env steps/s while collecting")
        print(format_training_table(rows))
    return 0
