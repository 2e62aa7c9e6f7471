"""Plan a bench (envs x variants x seeds), and run its training runs in parallel worker processes.

A bench folder holds one run folder per run at ``<env>/<variant>/seed_<k>/``; a variant is the
algorithm plus any swept settings (``crpo``, ``crpo-eta=2``, ``pdo-dual_lr=0.001``). Each run is
a plain ``algos.train.train`` into its folder, so running the same bench again skips the runs that
finished and resumes the others from their checkpoints. What a run folder holds and guarantees
(fingerprint, lock, checksum, atomic writes) is ``algos.run_folder``'s; before training anything,
:func:`check_settings` compares every existing run folder with the settings asked.

The executor is a seam: ``LocalExecutor`` runs each run in its own spawned process, at most
``jobs`` at a time, so a run that raises, or a worker that dies, costs only that run.
"""

from __future__ import annotations

import dataclasses
import itertools
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Protocol, Sequence

from algos.config import ConfigError, TrainConfig, apply_overrides, config_for_task
from algos.run_folder import CONFIG, ERROR, RunFolder, config_differences, count_metrics_rows, inspect_run, read_config

ERROR_FILE = ERROR
SWEEP_REFUSED = {"seed": "--seeds N", "algo": "--algos A,B", "env_id": "--env ID (repeatable)"}
"""Keys that name a run rather than a setting: a sweep over them would label runs wrongly."""


@dataclass(frozen=True)
class Sweep:
    """One ``--sweep KEY=V1,V2,...``: a setting and the values it takes."""

    key: str
    values: tuple[str, ...]

    @classmethod
    def parse(cls, text: str) -> "Sweep":
        key, sep, values = text.partition("=")
        key = key.strip().replace("-", "_")
        parts = tuple(v.strip() for v in values.split(",") if v.strip())
        if not sep or not key or not parts:
            raise ConfigError(f"--sweep expects KEY=V1,V2,..., got {text!r}")
        if key in SWEEP_REFUSED:
            raise ConfigError(f"--sweep {key}=... is not a setting to sweep; use {SWEEP_REFUSED[key]}")
        unique = unique_values(parts, f"--sweep {key}")
        return cls(key, unique)


def unique_values(values: Sequence[str], what: str) -> tuple[str, ...]:
    """``values`` without repeats (first occurrence kept), with a warning naming what was dropped."""
    unique = tuple(dict.fromkeys(values))
    if len(unique) < len(values):
        dropped = sorted({v for v in values if values.count(v) > 1})
        warnings.warn(f"{what}: repeated {', '.join(dropped)} dropped (each run is trained once)", stacklevel=3)
    return unique


@dataclass(frozen=True)
class RunSpec:
    """One training run of a bench: its config and its folder."""

    env_id: str
    variant: str
    seed: int
    config: TrainConfig
    out_dir: Path

    @property
    def label(self) -> str:
        return f"{self.env_id}/{self.variant}/seed_{self.seed}"


def variant_name(algo: str, settings: Sequence[tuple[str, str]]) -> str:
    """``crpo`` or ``crpo-eta=2`` (one ``-key=value`` per swept setting)."""
    return algo + "".join(f"-{key}={value}" for key, value in settings)


def plan_bench(
    out_dir: Path,
    env_ids: Sequence[str],
    algos: Sequence[str],
    seeds: int,
    iterations: int,
    overrides: Sequence[str] = (),
    sweeps: Sequence[Sweep] = (),
    algo_overrides: Optional[Mapping[str, Sequence[str]]] = None,
) -> list[RunSpec]:
    """Every run of the bench, its config validated (ConfigError names the bad setting).

    Seeds are 0 .. seeds-1. Sweeps cross with each other and with ``algos``; ``algo_overrides`` (a
    ``--preset``'s settings, by algorithm) apply first, then ``overrides`` (``--set``) to every run,
    then the swept value.
    """
    if seeds < 1:
        raise ConfigError(f"--seeds must be a positive integer, got {seeds}")
    if iterations < 1:
        raise ConfigError(f"--iterations must be a positive integer, got {iterations}")
    algos = unique_values(list(algos), "--algos")
    env_ids = unique_values(list(env_ids), "--env")
    keys = [s.key for s in sweeps]
    if len(set(keys)) < len(keys):
        raise ConfigError(f"--sweep names {', '.join(sorted({k for k in keys if keys.count(k) > 1}))} twice; "
                          f"give each key one --sweep with all its values")
    runs = []
    sweep_points = list(itertools.product(*[[(s.key, v) for v in s.values] for s in sweeps]))
    for env_id, algo, point in itertools.product(env_ids, algos, sweep_points):
        variant = variant_name(algo, point)
        for seed in range(seeds):
            base = config_for_task(env_id, algo=algo, seed=seed, iterations=iterations)
            config = apply_overrides(base, [*(algo_overrides or {}).get(algo, ()), *overrides,
                                            *(f"{k}={v}" for k, v in point)])
            config = apply_overrides(config, [f"algo={algo}", f"env_id={env_id}", f"seed={seed}"])
            config.validate()
            runs.append(RunSpec(env_id, variant, seed, config, out_dir / env_id / variant / f"seed_{seed}"))
    return runs


def completed_iterations(run_dir: Path) -> int:
    """Rows in a run's ``metrics.csv`` (0 when it has none yet), for progress."""
    return count_metrics_rows(run_dir)


def is_finished(run: RunSpec) -> bool:
    """The run's folder holds every iteration asked, its checksums intact (``run_folder.inspect_run``)."""
    return inspect_run(run.out_dir, run.config).state == "finished"


class SettingsConflict(ConfigError):
    """Run folders that hold runs with other settings than the bench asks; the message lists them."""


def check_settings(runs: Sequence[RunSpec], overwrite: bool = False,
                   resolve: Optional[Callable[[TrainConfig], TrainConfig]] = None) -> list[RunSpec]:
    """Compare each existing run folder with the config the bench would train there, before any training.

    A folder whose config differs (any key but a raised ``iterations``, which extends the run) is a
    conflict: SettingsConflict lists every such run and its keys (old -> new), unless
    ``overwrite``, when those folders are emptied to be retrained; they are returned. ``resolve``
    fills a config's defaults as ``train`` would (default: ``algos.train.resolve_run_config``).
    """
    if resolve is None:
        from algos.train import resolve_run_config as resolve
    conflicts: list[tuple[RunSpec, str]] = []
    resolved: dict[str, TrainConfig] = {}  # defaults do not depend on the seed: one resolve per variant
    for run in runs:
        if not (run.out_dir / CONFIG).exists():
            continue
        try:
            stored = read_config(run.out_dir)
        except (ConfigError, OSError) as error:
            conflicts.append((run, f"unreadable {CONFIG} ({str(error).splitlines()[0]})"))
            continue
        seedless = dataclasses.replace(run.config, seed=0)
        key = repr(seedless)
        if key not in resolved:
            resolved[key] = resolve(seedless)
        differences = config_differences(stored, dataclasses.replace(resolved[key], seed=run.seed),
                                         count_metrics_rows(run.out_dir))
        if differences:
            conflicts.append((run, "; ".join(differences)))
    if conflicts and not overwrite:
        listed = " | ".join(f"{run.label}: {what}" for run, what in conflicts[:5])
        more = f" | ... and {len(conflicts) - 5} more" if len(conflicts) > 5 else ""
        raise SettingsConflict(f"{len(conflicts)} run folder(s) hold runs with other settings ({listed}{more}); "
                               f"choose another --out, or pass --overwrite to retrain those runs")
    for run, _ in conflicts:
        RunFolder(run.out_dir).clear()
    return [run for run, _ in conflicts]


@dataclass
class RunOutcome:
    """How one run ended in this invocation."""

    run: RunSpec
    status: str  # "finished" | "skipped" | "failed"
    error: str = ""
    seconds: float = 0.0


class RunFailed(RuntimeError):
    """A run raised; the message is the first line of its error (the rest is in ``error.txt``)."""


def train_run(config: TrainConfig, out_dir: Path) -> None:
    """Train one run into its folder, resuming its checkpoint; on failure write ``error.txt``, raise RunFailed."""
    from algos.run_folder import FolderLocked
    from algos.train import train

    folder = RunFolder(out_dir)
    try:
        train(config, out_dir, resume=True, progress=False)
    except FolderLocked as error:  # another command works on it: not this run's failure to record
        raise RunFailed(str(error)) from None
    except Exception as error:  # noqa: BLE001 - the message is the run's report
        message = f"{type(error).__name__}: {error}".splitlines()[0]
        try:
            folder.write_error(message, traceback.format_exc())
        except Exception:  # noqa: BLE001 - a full disk: the message still reaches the bench
            pass
        raise RunFailed(message) from None
    folder.clear_error()


def read_error(run_dir: Path) -> str:
    """The first line of a failed run's ``error.txt``, or ''."""
    return RunFolder(run_dir).read_error()


class Executor(Protocol):
    """Runs a bench's runs; ``on_poll`` is called about once a second while they run."""

    def run_all(self, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]: ...


def _worker_loop(connection) -> None:
    """A persistent worker: train each (config, folder) received, answer ("ok" | "failed", message).

    The imports (torch, the trainers) are paid once per worker rather than once per run; every run
    seeds its own generators, so the order of runs in a worker changes no number. ``None`` stops it.

    Ctrl-C reaches the whole process group: the worker ignores SIGINT and leaves stopping to the
    bench, which terminates it (SIGTERM: a clean exit) and keeps what its runs committed. A worker whose bench
    died without stopping it (``kill -9``) notices within a second and exits rather than train on
    as an orphan.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # SIGTERM from the bench: leave through Python's normal exit (locks released, temporary files
    # removed, multiprocessing's semaphores unregistered) rather than die mid-flight.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    parent = os.getppid()

    def exit_when_orphaned() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=exit_when_orphaned, daemon=True).start()
    while True:
        task = connection.recv()
        if task is None:
            return
        config_json, out_dir = task
        try:
            train_run(TrainConfig.from_json_dict(config_json), Path(out_dir))  # train() sets torch's threads
        except RunFailed as error:
            connection.send(("failed", str(error)))
        else:
            connection.send(("ok", ""))


@dataclass
class _Worker:
    process: multiprocessing.process.BaseProcess
    connection: Any
    run: Optional[RunSpec] = None
    started: float = 0.0


@dataclass
class LocalExecutor:
    """``jobs`` spawned worker processes (one torch thread each), each training one run at a time.

    Workers live for the whole bench, so torch is imported once per worker, not once per run (about
    4.6 s of CPU each on this machine). A worker that dies (a crash, a kill) fails only its current
    run; a fresh worker takes its place for the runs still pending.
    """

    jobs: int = field(default_factory=lambda: os.cpu_count() or 1)
    poll_seconds: float = 0.5

    def run_all(self, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]:
        context = multiprocessing.get_context("spawn")
        pending = list(runs)
        workers: list[_Worker] = []
        outcomes: list[RunOutcome] = []
        last_poll = 0.0

        def start_worker() -> _Worker:
            ours, theirs = context.Pipe()
            process = context.Process(target=_worker_loop, args=(theirs,), daemon=True)
            process.start()
            theirs.close()
            return _Worker(process, ours)

        try:
            while pending or any(w.run is not None for w in workers):
                while len(workers) < min(self.jobs, len(pending) + sum(w.run is not None for w in workers)):
                    workers.append(start_worker())
                for index, worker in enumerate(workers):
                    if worker.run is None and pending and not worker.process.is_alive():
                        worker.process.join()
                        worker = workers[index] = start_worker()
                    if worker.run is None and pending:
                        worker.run, worker.started = pending.pop(0), time.perf_counter()
                        worker.connection.send((worker.run.config.to_json_dict(), str(worker.run.out_dir)))
                time.sleep(self.poll_seconds / 5)
                for index, worker in enumerate(workers):
                    if worker.run is None:
                        continue
                    run, seconds = worker.run, time.perf_counter() - worker.started
                    if worker.connection.poll():
                        try:
                            status, message = worker.connection.recv()
                        except (EOFError, OSError):  # it died (a dead pipe polls as readable)
                            status, message = "died", ""
                    elif not worker.process.is_alive():
                        status, message = "died", ""
                    else:
                        continue
                    if status == "ok" and is_finished(run):
                        outcomes.append(RunOutcome(run, "finished", seconds=seconds))
                    else:
                        if status == "died":
                            worker.process.join()
                            message = read_error(run.out_dir) or f"worker exited with code {worker.process.exitcode}"
                        outcomes.append(RunOutcome(run, "failed", message or read_error(run.out_dir), seconds))
                    worker.run = None
                    if status == "died":
                        workers[index] = start_worker()
                if time.perf_counter() - last_poll >= self.poll_seconds:
                    on_poll()
                    last_poll = time.perf_counter()
        except BaseException:  # an interrupt (BenchInterrupted, KeyboardInterrupt): stop the runs now
            for worker in workers:
                if worker.process.is_alive():
                    worker.process.terminate()
            raise
        finally:
            for worker in workers:
                if worker.process.is_alive() and worker.run is None:
                    try:
                        worker.connection.send(None)
                    except (BrokenPipeError, OSError):
                        pass
            for worker in workers:
                worker.process.join(timeout=5)
                if worker.process.is_alive():
                    worker.process.kill()
                    worker.process.join()
        on_poll()
        return outcomes


class BenchInterrupted(Exception):
    """SIGINT or SIGTERM during a bench; ``signum`` says which (exit status 128 + signum)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class interrupts_raise:
    """Within the block, SIGINT and SIGTERM raise :class:`BenchInterrupted` in the main thread."""

    def __enter__(self) -> "interrupts_raise":
        def handler(signum: int, _frame: Any) -> None:
            raise BenchInterrupted(signum)

        self._previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


def run_bench(runs: Sequence[RunSpec], executor: Executor, on_poll: Callable[[], None]) -> list[RunOutcome]:
    """Skip the finished runs, execute the rest, and return every run's outcome in plan order."""
    to_run = [run for run in runs if not is_finished(run)]
    outcomes = {o.run.label: o for o in executor.run_all(to_run, on_poll)} if to_run else {}
    return [outcomes.get(run.label, RunOutcome(run, "skipped")) for run in runs]


def bench_progress(runs: Iterable[RunSpec], finished_runs: Optional[set] = None) -> tuple[int, int, int]:
    """(iterations done, iterations planned, runs finished), read from the run folders.

    ``finished_runs``, a set kept between calls, remembers the runs already found finished, so that
    a poll reads only the metrics of the runs still going.
    """
    done = planned = finished = 0
    for run in runs:
        planned += run.config.iterations
        if finished_runs is not None and run.label in finished_runs:
            done += run.config.iterations
            finished += 1
            continue
        rows = min(completed_iterations(run.out_dir), run.config.iterations)
        done += rows
        if rows >= run.config.iterations:
            finished += 1
            if finished_runs is not None:
                finished_runs.add(run.label)
    return done, planned, finished
