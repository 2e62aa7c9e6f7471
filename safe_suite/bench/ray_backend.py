"""The bench on Ray: each run is one Ray task asking for one CPU.

Where the task writes its run folder depends on whether it can see the bench folder:

* **shared output folder** (a local path on a one-machine cluster, or a file system mounted at the
  same path on every node): the driver writes a token into ``<bench>/.ray_bench_token``; a task
  that reads the same token there trains straight into its run folder, as the local backend does;
* **otherwise** the driver sends the run folder's current files (to resume from its checkpoint),
  the task trains in a temporary folder on its node and returns the folder's files, and the driver
  writes them.

Resume semantics are those of the local backend (finished runs are skipped, unfinished ones
resume from their checkpoints). A task whose worker dies (killed, node lost) is retried up to
``max_retries`` times, each retry resuming from the last checkpoint; a run that raises is not
retried (it would raise again) and is reported as failed, the others going on.
"""

from __future__ import annotations

import os
import secrets
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from algos.config import TrainConfig

from safe_suite.bench.runner import RunFailed, RunOutcome, RunSpec, is_finished, read_error, train_run

TOKEN_FILE = ".ray_bench_token"
INSTALL_HINT = "Ray is not installed; install it with: pip install -e '.[ray]'  (or pip install 'ray>=2.40')"


def import_ray():
    """The ``ray`` module, or ImportError with the install command."""
    try:
        import ray
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return ray


def _folder_files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} if folder.is_dir() else {}


def _write_files(folder: Path, files: dict[str, bytes]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        tmp = folder / f".{name}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, folder / name)


def _train_task(config_json: dict, out_dir: str, token_path: str, token: str,
                files: dict[str, bytes] | None) -> dict[str, bytes] | None:
    """Body of one Ray task: train a run; return its files when the bench folder is not shared."""
    config = TrainConfig.from_json_dict(config_json)  # train() sets torch's threads from it
    try:
        shared = Path(token_path).read_text() == token
    except OSError:
        shared = False
    if shared:
        train_run(config, Path(out_dir))
        return None
    with tempfile.TemporaryDirectory(prefix="safe_suite_run_") as tmp:
        folder = Path(tmp) / "run"
        _write_files(folder, files or {})
        try:
            train_run(config, folder)
        except RunFailed as error:
            raise RunFailed(f"{error} (run trained on a node without the bench folder)") from None
        return _folder_files(folder)


@dataclass
class RayExecutor:
    """Runs a bench's runs as Ray tasks of one CPU each.

    ``address``: a running cluster to connect to (``ray://...`` or ``host:port``); None connects
    to ``RAY_ADDRESS`` when it is set and otherwise starts a local cluster of ``num_cpus`` CPUs.
    """

    address: str | None = None
    num_cpus: int | None = None
    max_retries: int = 2
    poll_seconds: float = 0.5

    def run_all(self, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]:
        ray = import_ray()
        started_here = not ray.is_initialized()
        if started_here:
            address = self.address or os.environ.get("RAY_ADDRESS") or None
            ray.init(
                address=address,
                num_cpus=None if address else self.num_cpus,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
        try:
            return self._run(ray, runs, on_poll)
        finally:
            if started_here:
                ray.shutdown()

    def _run(self, ray, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]:
        bench_dir = runs[0].out_dir.parents[2] if runs else Path(".")
        bench_dir.mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(16)
        token_path = bench_dir / TOKEN_FILE
        token_path.write_text(token)
        task = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_train_task)
        pending = {}
        for run in runs:
            ref = task.remote(run.config.to_json_dict(), str(run.out_dir.resolve()), str(token_path.resolve()),
                              token, _folder_files(run.out_dir))
            pending[ref] = (run, time.perf_counter())
        outcomes = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=self.poll_seconds)
            for ref in ready:
                run, started = pending.pop(ref)
                seconds = time.perf_counter() - started
                try:
                    files = ray.get(ref)
                except ray.exceptions.RayTaskError as error:
                    cause = error.as_instanceof_cause() if hasattr(error, "as_instanceof_cause") else error
                    message = read_error(run.out_dir) or str(cause).strip().splitlines()[-1]
                    outcomes.append(RunOutcome(run, "failed", message, seconds))
                    continue
                except ray.exceptions.RayError as error:  # the worker died more than max_retries times
                    message = f"{type(error).__name__} after {self.max_retries} retries: {str(error).splitlines()[0]}"
                    outcomes.append(RunOutcome(run, "failed", message, seconds))
                    continue
                if files is not None:
                    _write_files(run.out_dir, files)
                status = "finished" if is_finished(run) else "failed"
                outcomes.append(RunOutcome(run, status, "" if status == "finished" else "run ended early", seconds))
            on_poll()
        token_path.unlink(missing_ok=True)
        return outcomes
