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

Connecting to a cluster (``--ray-address``, or ``RAY_ADDRESS``) is bounded: a TCP probe of its
host and port first (a refused port or an unknown host fails at once), then ``ray.init`` waited
for at most ``connect_timeout_s`` (Ray itself retries an address that answers but is not a Ray
head for ever). Either failure is :class:`RayConnectionError`, one line naming the address.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

from algos.config import TrainConfig
from algos.run_folder import CHECKPOINT, ERROR, MANIFEST, RunFolder, RunFolderError, atomic_write, atomic_write_text
from safe_suite.bench.runner import RunFailed, RunOutcome, RunSpec, is_finished, read_error, train_run

TOKEN_FILE = ".ray_bench_token"
INSTALL_HINT = "Ray is not installed; install it with: pip install -e '.[ray]'  (or pip install 'ray>=2.40')"
CONNECT_TIMEOUT_S = 30.0
"""The longest ``bench --backend ray`` waits to join a cluster at an address (probe and ray.init)."""
PROBE_TIMEOUT_S = 10.0
"""The longest the TCP probe of the address's host and port waits for an answer."""


class RayConnectionError(RuntimeError):
    """The Ray cluster at an address cannot be reached or joined; the message is one line naming it."""


def import_ray():
    """The ``ray`` module, or ImportError with the install command."""
    try:
        import ray
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return ray


# --- connecting -----------------------------------------------------------------------------------


def split_address(address: str) -> Optional[tuple[str, int]]:
    """(host, port) of ``host:port``, ``[v6]:port`` or ``ray://host:port``; None when there is no port."""
    match = re.fullmatch(r"(?:[a-z][a-z0-9+.-]*://)?(\[[^\]]+\]|[^:/\[\]]+):(\d+)/?", address.strip())
    if not match:
        return None
    return match.group(1).strip("[]"), int(match.group(2))


def probe_address(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """RayConnectionError (one line) when nothing answers a TCP connect to the address's host and port.

    An address without a port (``auto``, a bare host) is left to ``ray.init``. A port that answers
    may still not be Ray's; :func:`connect` bounds the wait for that case.
    """
    host_port = split_address(address)
    if host_port is None:
        return
    host, port = host_port
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except socket.gaierror:
        raise RayConnectionError(_connection_message(address, f"unknown host {host!r}")) from None
    except ConnectionRefusedError:
        raise RayConnectionError(_connection_message(address, f"connection refused (nothing listens on port {port})")) from None
    except (socket.timeout, TimeoutError):
        raise RayConnectionError(_connection_message(address, f"no answer within {timeout_s:g} s")) from None
    except OSError as error:
        raise RayConnectionError(_connection_message(address, error.strerror or str(error))) from None


def _connection_message(address: str, why: str) -> str:
    return (f"cannot connect to the Ray cluster at {address}: {why}; check --ray-address (or RAY_ADDRESS), "
            f"or leave both unset to start a local cluster")


class _QuietThreadWarning(logging.Filter):
    """Drops ray.init's "SIGTERM handler is not set" warning: ray.init runs in a thread on purpose."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "SIGTERM handler" not in record.getMessage()


def connect(ray: Any, address: str, timeout_s: float = CONNECT_TIMEOUT_S, **init_kwargs: Any) -> None:
    """``ray.init(address=address, **init_kwargs)``, within ``timeout_s`` or RayConnectionError.

    The probe and ``ray.init`` run in a daemon thread: Ray retries an address that answers but is
    not a Ray head for ever, inside its C++ client, which no signal interrupts. After a timeout
    the thread is left behind; the bench then ends, and the process with it.
    """
    started = time.monotonic()
    outcome: dict[str, BaseException] = {}

    def attempt() -> None:
        try:
            probe_address(address, min(PROBE_TIMEOUT_S, timeout_s))
            ray.init(address=address, **init_kwargs)
        except BaseException as error:  # noqa: BLE001 - handed to the waiting thread
            outcome["error"] = error

    quiet = _QuietThreadWarning()
    logging.getLogger("ray._private.worker").addFilter(quiet)
    try:
        thread = threading.Thread(target=attempt, name="ray-connect", daemon=True)
        thread.start()
        thread.join(timeout_s)
    finally:
        logging.getLogger("ray._private.worker").removeFilter(quiet)
    if thread.is_alive():
        raise RayConnectionError(_connection_message(
            address, f"its port answers, but Ray did not connect within {timeout_s:g} s (is it a Ray head's "
                     f"address, host:6379 by default, or ray://host:10001?)"))
    error = outcome.get("error")
    if isinstance(error, RayConnectionError):
        raise error
    if error is not None:
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise RayConnectionError(_connection_message(
            address, f"{type(error).__name__}: {first_line} (after {time.monotonic() - started:.0f} s)")) from None


# --- moving run folders --------------------------------------------------------------------------


def _folder_files(folder: Path) -> dict[str, bytes]:
    """The run folder's files by name; hidden ones (the lock, temporary files) stay where they are."""
    if not folder.is_dir():
        return {}
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")}


def write_returned_files(folder: Path, files: dict[str, bytes]) -> None:
    """Write the files a task returned into the driver's run folder, in ``algos.run_folder``'s order.

    Each file is written atomically; the checkpoint (the commit point) goes first and ``run.json``
    (which says whether the run finished, with the checksums of its config and metrics) last. An
    ``error.txt`` the task did not return is removed: the run it described has since succeeded.
    """
    folder.mkdir(parents=True, exist_ok=True)
    names = [name for name in files if "/" not in name and not name.startswith(".")]
    order = {CHECKPOINT: 0, MANIFEST: 2}
    for name in sorted(names, key=lambda n: order.get(n, 1)):
        atomic_write(folder / name, files[name])
    if ERROR not in files:
        (folder / ERROR).unlink(missing_ok=True)


def _record_failure(folder: Path, message: str, details: str) -> None:
    """``error.txt`` in the driver's run folder, so that ``report`` lists the run as failed."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        RunFolder(folder).write_error(message, details)
    except (OSError, RunFolderError):  # a full disk: the bench still prints the message
        pass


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
        write_returned_files(folder, files or {})
        try:
            train_run(config, folder)
        except RunFailed as error:
            raise RunFailed(f"{error} (run trained on a node without the bench folder)") from None
        return _folder_files(folder)


@dataclass
class RayExecutor:
    """Runs a bench's runs as Ray tasks of one CPU each.

    ``address``: a running cluster to connect to (``ray://...`` or ``host:port``); None connects
    to ``RAY_ADDRESS`` when it is set and otherwise starts a local cluster of ``num_cpus`` CPUs
    (so does ``"local"``). Joining a cluster takes at most ``connect_timeout_s``, else
    :class:`RayConnectionError`.
    """

    address: str | None = None
    num_cpus: int | None = None
    max_retries: int = 2
    poll_seconds: float = 0.5
    connect_timeout_s: float = CONNECT_TIMEOUT_S

    def run_all(self, runs: Sequence[RunSpec], on_poll: Callable[[], None]) -> list[RunOutcome]:
        ray = import_ray()
        started_here = not ray.is_initialized()
        if started_here:
            address = self.address or os.environ.get("RAY_ADDRESS") or None
            options = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            if address is None or address == "local":
                ray.init(address=address, num_cpus=self.num_cpus, **options)
            else:
                connect(ray, address, self.connect_timeout_s, **options)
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
        atomic_write_text(token_path, token)
        task = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_train_task)
        pending = {}
        for run in runs:
            ref = task.remote(run.config.to_json_dict(), str(run.out_dir.resolve()), str(token_path.resolve()),
                              token, _folder_files(run.out_dir))
            pending[ref] = (run, time.perf_counter())
        try:
            outcomes = self._collect(ray, pending, on_poll)
        except BaseException:  # SIGINT / SIGTERM (BenchInterrupted): stop the tasks on a cluster too
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        token_path.unlink(missing_ok=True)
        return outcomes

    def _collect(self, ray, pending: dict, on_poll: Callable[[], None]) -> list[RunOutcome]:
        """Wait for every task of ``pending`` (ref -> (run, start)), turning each into its outcome."""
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
                    message = read_error(run.out_dir)
                    if not message:  # trained on a node without the bench folder: record it here
                        message = str(cause).strip().splitlines()[-1]
                        _record_failure(run.out_dir, message, str(cause))
                    outcomes.append(RunOutcome(run, "failed", message, seconds))
                    continue
                except ray.exceptions.RayError as error:  # the worker died more than max_retries times
                    message = f"{type(error).__name__} after {self.max_retries} retries: {str(error).splitlines()[0]}"
                    outcomes.append(RunOutcome(run, "failed", message, seconds))
                    continue
                if files is not None:
                    write_returned_files(run.out_dir, files)
                status = "finished" if is_finished(run) else "failed"
                outcomes.append(RunOutcome(run, status, "" if status == "finished" else "run ended early", seconds))
            on_poll()
        return outcomes
