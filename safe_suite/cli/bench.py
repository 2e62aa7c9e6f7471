"""``safe-suite bench``: train every (env, variant, seed) of a plan in parallel, then print the report.

The runs go to ``<out>/<env>/<variant>/seed_<k>/``; a finished run is skipped, an unfinished one
resumes, and the report (:func:`safe_suite.bench.report.report_command`) follows. Bad arguments end
with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

from algos.config import ALGORITHMS, PAPER_ALGORITHMS, ConfigError, preset_assignments
from safe_suite.bench.report import report_command
from safe_suite.bench.runner import (
    BenchInterrupted,
    LocalExecutor,
    Sweep,
    bench_progress,
    check_settings,
    interrupts_raise,
    plan_bench,
    run_bench,
)

HELP = "compare algorithms over seeds: runs in parallel, a table, summaries and figures"
DEFAULT_ENV = "SafeCartPole-v0"
DEFAULT_SEEDS = 3
DEFAULT_ITERATIONS = 100
DEFAULT_OUT = "bench"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``bench``'s options to ``parser``."""
    parser.add_argument("--env", dest="envs", action="append", metavar="ID",
                        help=f"env id, repeatable (default {DEFAULT_ENV})")
    parser.add_argument("--algos", default=",".join(PAPER_ALGORITHMS),
                        help=f"comma-separated algorithms: {','.join(ALGORITHMS)} (default {','.join(PAPER_ALGORITHMS)})")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help=f"seeds 0..N-1 per variant (default {DEFAULT_SEEDS})")
    parser.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS,
                        help=f"training iterations per run (default {DEFAULT_ITERATIONS})")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="runs in parallel, one process each (default: the number of cores)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"bench folder (default ./{DEFAULT_OUT})")
    parser.add_argument("--preset", default=None, metavar="NAME",
                        help="a named set of recommended settings for every run (safe-suite train --help lists them), "
                             "applied before --set")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a run setting for every run (see safe-suite train --help), repeatable")
    parser.add_argument("--sweep", dest="sweeps", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="one variant per value, crossed with --algos (e.g. eta=10,5,2), repeatable")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: a process per run on this machine (default); ray: one Ray task per run")
    parser.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="Ray cluster to connect to (default: RAY_ADDRESS if set, else a local cluster of --jobs CPUs)")
    parser.add_argument("--overwrite", action="store_true",
                        help="retrain the runs whose folders hold other settings (default: stop and list them)")
    parser.add_argument("--quiet", action="store_true", help="no live progress bar (it goes to stderr)")


def _executor(args: argparse.Namespace, jobs: int):
    if args.backend == "ray":
        from safe_suite.bench.ray_backend import RayExecutor, import_ray

        import_ray()  # ImportError with the install command
        return RayExecutor(address=args.ray_address, num_cpus=args.jobs)
    if args.ray_address:
        raise ConfigError("--ray-address needs --backend ray")
    return LocalExecutor(jobs=jobs)


def run(args: argparse.Namespace) -> int:
    """Plan, train and report the bench; 0 when every run finished and is counted, 1 if not, 2 for bad arguments."""
    from algos.run_folder import FolderLock, FolderLocked, RunFolderError

    out = Path(args.out)
    envs = args.envs or [DEFAULT_ENV]
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    try:
        unknown = [a for a in algos if a not in ALGORITHMS]
        if unknown or not algos:
            raise ConfigError(f"--algos got {args.algos!r}; expected a comma-separated subset of {','.join(ALGORITHMS)}")
        if args.jobs < 1:
            raise ConfigError(f"--jobs must be a positive integer, got {args.jobs}")
        for env_id in envs:
            _check_env(env_id)
        sweeps = [Sweep.parse(text) for text in args.sweeps]
        preset = preset_assignments(args.preset, algos) if getattr(args, "preset", None) else {}
        runs = plan_bench(out, envs, algos, args.seeds, args.iterations, args.overrides, sweeps, preset)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is an existing file; expected a folder")
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK):
            raise ConfigError(f"--out {out} is not writable")
        lock = FolderLock(out, what="bench folder")
    except FolderLocked as error:
        print(f"safe-suite bench: error: {error}", file=sys.stderr)
        return 2
    except (ConfigError, RunFolderError, OSError, ImportError) as error:
        print(f"safe-suite bench: error: {error}", file=sys.stderr)
        return 2
    try:
        return _run_locked(args, out, envs, runs)
    finally:
        lock.release()


def _run_locked(args: argparse.Namespace, out: Path, envs: list[str], runs: list) -> int:
    from algos.run_folder import RunFolderError

    try:
        retrained = check_settings(runs, overwrite=args.overwrite)
        done, planned, finished = bench_progress(runs)
        jobs = min(args.jobs, max(len(runs) - finished, 1))
        executor = _executor(args, jobs)
    except (ConfigError, RunFolderError, OSError, ImportError) as error:
        print(f"safe-suite bench: error: {error}", file=sys.stderr)
        return 2

    print(f"safe-suite bench: {len(runs)} runs ({len(envs)} env x {len(runs) // len(envs) // args.seeds} variants "
          f"x {args.seeds} seeds), {args.iterations} iterations each, {jobs} parallel jobs ({args.backend}), into {out}/"
          + (f"; {finished} already finished, {done}/{planned} iterations done" if done else "")
          + (f"; {len(retrained)} run(s) with other settings emptied to retrain (--overwrite)" if retrained else ""))
    sys.stdout.flush()
    bar = _progress_bar(planned, done, args.quiet)
    start = time.perf_counter()

    seen_finished: set = set()

    def on_poll() -> None:
        now_done, _, now_finished = bench_progress(runs, seen_finished)
        if bar is not None:
            bar.set_postfix_str(f"runs {now_finished}/{len(runs)} done", refresh=False)
            bar.update(now_done - bar.n)

    try:
        with interrupts_raise():
            outcomes = run_bench(runs, executor, on_poll)
    except _connection_errors(args) as error:
        print(f"safe-suite bench: error: {error}", file=sys.stderr)
        return 1
    except (BenchInterrupted, KeyboardInterrupt) as interrupt:
        if bar is not None:
            bar.close()
        signum = getattr(interrupt, "signum", signal.SIGINT)
        print(f"safe-suite bench: interrupted ({signal.Signals(signum).name}); what finished is kept; "
              f"run the same command again to resume", file=sys.stderr)
        return 128 + int(signum)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - start
    failed = [o for o in outcomes if o.status == "failed"]
    trained = sum(o.status == "finished" for o in outcomes)
    skipped = sum(o.status == "skipped" for o in outcomes)
    print(f"trained {trained} runs, skipped {skipped} already finished, {len(failed)} failed, in {elapsed:,.0f} s")
    for outcome in failed:
        print(f"FAILED {outcome.run.label}: {outcome.error} (see {outcome.run.out_dir / 'error.txt'})")
    print()
    status = report_command(out, name="safe-suite bench")
    return max(status, 1 if failed else 0)


def _connection_errors(args: argparse.Namespace) -> tuple[type[BaseException], ...]:
    """The executor's "cannot reach the cluster" errors (none for the local backend)."""
    if args.backend != "ray":
        return ()
    from safe_suite.bench.ray_backend import RayConnectionError

    return (RayConnectionError,)


def _check_env(env_id: str) -> None:
    from algos.train import check_env_id

    check_env_id(env_id)


def _progress_bar(total: int, initial: int, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="it", desc="bench", dynamic_ncols=True, file=sys.stderr)
