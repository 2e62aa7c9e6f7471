"""Plan a bench (envs x variants x seeds), and run its training runs in parallel worker processes.

A bench folder holds one run folder per run at ``<env>/<variant>/seed_<k>/``; a variant is the
algorithm plus any swept settings (``crpo``, ``crpo-eta=2``, ``pdo-dual_lr=0.001``). Each run is
a plain ``algos.train.train`` into its folder, so running the same bench again skips the runs that
finished (their ``metrics.csv`` has every iteration) and resumes the others from their checkpoints.

The executor is a seam: ``LocalExecutor`` runs each run in its own spawned process, at most
``jobs`` at a time, so a run that raises, or a worker that dies, costs only that run.
"""

from __future__ import annotations

import csv
import itertools
import multiprocessing
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Protocol, Sequence

from algos.config import ConfigError, TrainConfig, apply_overrides

METRICS = "metrics.csv"
ERROR_FILE = "error.txt"


@dataclass(frozen=True)
class Sweep:
    """One ``--sweep KEY=V1,V2,...``: a setting and the values it takes."""

    key: str
    values: tuple[str, ...]

    @classmethod
    def parse(cls, text: str) -> "Sweep":
        key, sep, values = text.partition("=")
        parts = tuple(v.strip() for v in values.split(",") if v.strip())
        if not sep or not key.strip() or not parts:
            raise ConfigError(f"--sweep expects KEY=V1,V2,..., got {text!r}")
        return cls(key.strip().replace("-", "_"), parts)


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
) -> list[RunSpec]:
    """Every run of the bench, its config validated (ConfigError names the bad setting).

    Seeds are 0 .. seeds-1. Sweeps cross with each other and with ``algos``; ``overrides``
    (``--set``) apply to every run, before the swept value.
    """
    if seeds < 1:
        raise ConfigError(f"--seeds must be a positive integer, got {seeds}")
    if iterations < 1:
        raise ConfigError(f"--iterations must be a positive integer, got {iterations}")
    runs = []
    sweep_points = list(itertools.product(*[[(s.key, v) for v in s.values] for s in sweeps]))
    for env_id, algo, point in itertools.product(env_ids, algos, sweep_points):
        variant = variant_name(algo, point)
        for seed in range(seeds):
            base = TrainConfig(algo=algo, env_id=env_id, seed=seed, iterations=iterations)
            config = apply_overrides(base, [*overrides, *(f"{k}={v}" for k, v in point)])
            config = apply_overrides(config, [f"algo={algo}", f"env_id={env_id}", f"seed={seed}"])
            config.validate()
            runs.append(RunSpec(env_id, variant, seed, config, out_dir / env_id / variant / f"seed_{seed}"))
    return runs


def completed_iterations(run_dir: Path) -> int:
    """Rows in a run's ``metrics.csv`` (0 when it has none yet); the file is written atomically."""
    try:
        with open(run_dir / METRICS, newline="") as handle:
            return max(sum(1 for _ in csv.reader(handle)) - 1, 0)
    except FileNotFoundError:
        return 0


def is_finished(run: RunSpec) -> bool:
    return completed_iterations(run.out_dir) >= run.config.iterations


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
    from algos.train import train

    out_dir.mkdir(parents=True, exist_ok=True)
    error_path = out_dir / ERROR_FILE
    try:
        train(config, out_dir, resume=True, progress=False)
    except Exception as error:  # noqa: BLE001 - the message is the run's report
        message = f"{type(error).__name__}: {error}".splitlines()[0]
        tmp = error_path.with_suffix(".tmp")
        tmp.write_text(message + "\n\n" + traceback.format_exc())
        os.replace(tmp, error_path)
        raise RunFailed(message) from None
    error_path.unlink(missing_ok=True)


def read_error(run_dir: Path) -> str:
    """The first line of a failed run's ``error.txt``, or ''."""
    try:
        return (run_dir / ERROR_FILE).read_text().splitlines()[0]
    except (FileNotFoundError, IndexError):
        return ""


class Executor(Protocol):
    """Runs a bench's runs; ``on_poll`` is called about once a second while they run."""

    def run_all(self, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]: ...


def _worker_loop(connection) -> None:
    """A persistent worker: train each (config, folder) received, answer ("ok" | "failed", message).

    The imports (torch, the trainers) are paid once per worker rather than once per run; every run
    seeds its own generators, so the order of runs in a worker changes no number. ``None`` stops it.
    """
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
        finally:
            for worker in workers:
                if worker.process.is_alive():
                    try:
                        worker.connection.send(None)
                    except (BrokenPipeError, OSError):
                        pass
            for worker in workers:
                worker.process.join(timeout=5)
                if worker.process.is_alive():
                    worker.process.kill()
        on_poll()
        return outcomes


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
