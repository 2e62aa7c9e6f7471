"""The run folder: its files, their formats, and what a bench folder guarantees.

This module is the only one that opens a run folder's files; ``algos.train``, ``algos.evaluate``,
``safe-suite bench``, ``report`` and ``record`` all go through it. A run folder
(``safe-suite train --out DIR``, or ``<bench>/<env>/<variant>/seed_<k>/``) holds:

==================  ==============================================================================
``config.json``     the run's whole config, every default resolved (JSON; ``TrainConfig`` keys)
``run.json``        the manifest: format, the config's fingerprint, the iterations at which the run
                    finished (two or more entries when a finished run was extended), and once it
                    has finished, the sha256 of its final ``config.json`` and ``metrics.csv``
``checkpoint.pt``   the whole training state, **the commit point** of an iteration
``policy_out.pt``   CRPO's output policy w_out (uniform over N_0)
``metrics.csv``     one row per committed iteration, rewritten from the checkpoint
``error.txt``       why the run last failed (first line: the message), removed when it succeeds
``.lock``           ``flock``-ed while a command works on the folder; holds the holder's pid
==================  ==============================================================================

Guarantees:

* **Fingerprint.** The sha256 of the config without ``iterations`` (canonical JSON). A bench or a
  ``--resume`` that meets a run with other settings stops before training and names the keys;
  raising ``iterations`` is the one change allowed (the run is extended, and the manifest says so).
* **Lock.** A command holds an exclusive ``flock`` on ``.lock`` while it works on the folder; a
  second command fails at once with :class:`FolderLocked`, naming the holder's pid.
* **Checksum.** ``checkpoint.pt`` and ``policy_out.pt`` start with a header line holding the
  sha256 of the bytes after it; :func:`load_torch_file` checks it before ``torch.load``
  (``weights_only=True``), and a mismatch is :class:`CorruptFile` naming the file.
* **Atomic writes.** Every file is written to a temporary file in the same folder, fsync-ed and
  renamed over the old one (``os.replace``), with the mode the umask gives; a failed write (a full
  disk, no permission) removes the temporary file and leaves the old file as it was, and raises
  :class:`RunFolderError` naming the path and the error.
* **Order.** An iteration is committed when its checkpoint is on disk; ``metrics.csv`` and
  ``policy_out.pt`` follow from it, and a resume rewrites them from the checkpoint, so a crash
  between two writes leaves nothing a resume repeats or loses.
* **Files are data.** A config read from a file names only an env id that ``safe_suite`` registers
  (no ``module:Id`` import), and its network sizes are bounded (``TrainConfig.validate``).
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

from algos.config import ConfigError, TrainConfig

CONFIG = "config.json"
MANIFEST = "run.json"
CHECKPOINT = "checkpoint.pt"
OUTPUT_POLICY = "policy_out.pt"
METRICS = "metrics.csv"
ERROR = "error.txt"
LOCK = ".lock"

MANIFEST_FORMAT = 2
"""Run folders of format 1 (before checksums and manifests) are refused with a message."""
TORCH_HEADER = b"safe-suite torch file, sha256 "
"""First bytes of checkpoint.pt and policy_out.pt; 64 hex digits and a newline follow."""


class RunFolderError(RuntimeError):
    """A run folder that cannot be read or written as asked; the message names the file and what to do."""


class CorruptFile(RunFolderError):
    """A checksum mismatch, or a file that is not what its name says."""


class FolderLocked(RunFolderError):
    """Another command holds the folder's lock."""


# --- atomic writes ----------------------------------------------------------------------------------


def _file_mode() -> int:
    """0666 less the process's umask: what ``open(path, "w")`` would create (mkstemp makes 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path``: temporary file in the same folder, fsync, ``os.replace``.

    Raises RunFolderError naming the path and the error (ENOSPC, EACCES, ...); the temporary file
    is removed and the old file, if any, stays as it was.
    """
    path = Path(path)
    tmp: Optional[str] = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as handle:
            os.fchmod(handle.fileno(), _file_mode())
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as error:
        raise RunFolderError(f"cannot write {path}: {error.strerror or error}") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, text.encode())


# --- checksummed torch files ------------------------------------------------------------------------


def save_torch_file(path: Path, obj: Any) -> None:
    """``torch.save`` ``obj`` behind a header holding the sha256 of the saved bytes, atomically."""
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    payload = buffer.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    atomic_write(path, TORCH_HEADER + digest + b"\n" + payload)


def load_torch_file(path: Path) -> Any:
    """The object of a :func:`save_torch_file` file, its checksum verified before ``torch.load``.

    Raises FileNotFoundError, or CorruptFile with a one-line message naming the file.
    """
    import torch

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as error:
        raise RunFolderError(f"cannot read {path}: {error.strerror or error}") from None
    header_length = len(TORCH_HEADER) + 65
    if not data.startswith(TORCH_HEADER) or data[header_length - 1:header_length] != b"\n":
        raise CorruptFile(f"{path} is not a safe-suite checkpoint or policy file (no checksum header; "
                          f"files written before safe-suite 0.2 are not read); retrain the run")
    expected = data[len(TORCH_HEADER):header_length - 1].decode("ascii", errors="replace")
    payload = data[header_length:]
    if hashlib.sha256(payload).hexdigest() != expected:
        raise CorruptFile(f"{path} is corrupted: its sha256 does not match the checksum saved with it; "
                          f"retrain the run (bench: --overwrite) or restore the file from a copy")
    try:
        return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - verified bytes that torch still refuses
        raise CorruptFile(f"{path} passed its checksum but torch cannot load it "
                          f"({type(error).__name__}); retrain the run") from None


# --- configs read from files --------------------------------------------------------------------------


def fingerprint(config: Mapping[str, Any] | TrainConfig) -> str:
    """sha256 of the config without ``iterations`` (sorted keys, compact JSON): what a run's numbers depend on."""
    data = config.to_json_dict() if isinstance(config, TrainConfig) else dict(config)
    data.pop("iterations", None)
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()


def check_suite_env_id(env_id: str, source: str) -> str:
    """``env_id`` when safe_suite registers it (a ``safe_suite:`` prefix is allowed), else ConfigError.

    Used for ids read from files: a ``module:Id`` there would make Gymnasium import ``module``.
    """
    import safe_suite

    bare = env_id[len("safe_suite:"):] if env_id.startswith("safe_suite:") else env_id
    if bare not in safe_suite.ALL_ENV_IDS:
        raise ConfigError(f"{source} names env {env_id!r}, which safe_suite does not register; "
                          f"expected one of {', '.join(safe_suite.ENV_IDS)}")
    return env_id


def config_from_data(data: Any, source: str) -> TrainConfig:
    """A TrainConfig from JSON data read from ``source`` (a file): keys, types, env id and sizes checked."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source} does not hold a run config (a JSON object of TrainConfig keys)")
    try:
        config = TrainConfig.from_json_dict(data).validate()
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None
    check_suite_env_id(config.env_id, source)
    return config


def read_config(folder: Path) -> TrainConfig:
    """The run's ``config.json``; FileNotFoundError, or ConfigError naming the file and the problem."""
    return _read_config_data(folder)[1]


def _read_config_data(folder: Path) -> tuple[dict, TrainConfig]:
    """``config.json`` as stored (its fingerprint is of these keys: a field added to TrainConfig
    later does not change it) and as a checked TrainConfig."""
    path = Path(folder) / CONFIG
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"cannot read {path}: {error}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ConfigError(f"{path} is not valid JSON ({error.msg} at line {error.lineno})") from None
    return data, config_from_data(data, str(path))


def config_differences(stored: TrainConfig, asked: TrainConfig, iterations_done: int = 0) -> list[str]:
    """``key old -> new`` for every setting that differs but ``iterations``, which may change as long
    as it does not drop iterations the run already has (``iterations_done``)."""
    old, new = stored.to_json_dict(), asked.to_json_dict()
    differences = [f"{key} {old[key]!r} -> {new[key]!r}" for key in old if key != "iterations" and old[key] != new[key]]
    if asked.iterations < iterations_done:
        differences.append(f"iterations {iterations_done} done -> {asked.iterations} (a run is not shortened)")
    return differences


# --- the manifest ------------------------------------------------------------------------------------


@dataclass
class Manifest:
    """``run.json``: what the folder's run is and whether it finished."""

    fingerprint: str
    finished_at: list[int] = field(default_factory=list)
    """The iterations at which the run finished, in order; a second entry means it was extended."""
    finished: bool = False
    config_sha256: str = ""
    metrics_sha256: str = ""
    format: int = MANIFEST_FORMAT

    @property
    def extended_from(self) -> Optional[int]:
        """The iterations the run first finished with, when it was later extended."""
        return self.finished_at[0] if len(self.finished_at) > 1 else None


def read_manifest(folder: Path) -> Manifest:
    """The folder's ``run.json``; FileNotFoundError, or RunFolderError for an unreadable or foreign one."""
    path = Path(folder) / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RunFolderError(f"{path} is unreadable ({error})") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise RunFolderError(f"{path} is not a run manifest of format {MANIFEST_FORMAT}")
    try:
        return Manifest(fingerprint=str(data["fingerprint"]), finished_at=[int(i) for i in data["finished_at"]],
                        finished=bool(data["finished"]), config_sha256=str(data.get("config_sha256", "")),
                        metrics_sha256=str(data.get("metrics_sha256", "")))
    except (KeyError, TypeError, ValueError):
        raise RunFolderError(f"{path} is missing fields of a run manifest") from None


def write_manifest(folder: Path, manifest: Manifest) -> None:
    data = {"format": manifest.format, "fingerprint": manifest.fingerprint, "finished_at": manifest.finished_at,
            "finished": manifest.finished, "config_sha256": manifest.config_sha256,
            "metrics_sha256": manifest.metrics_sha256}
    atomic_write_text(Path(folder) / MANIFEST, json.dumps(data, indent=2) + "\n")


def _sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- metrics.csv ----------------------------------------------------------------------------------


def metrics_text(rows: Sequence[Mapping[str, Any]]) -> str:
    text = io.StringIO()
    if rows:
        writer = csv.DictWriter(text, fieldnames=list(rows[0].keys()), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return text.getvalue()


def read_metrics(folder: Path) -> list[dict[str, str]]:
    """The rows of ``metrics.csv``; FileNotFoundError, or RunFolderError for an unreadable file."""
    path = Path(folder) / METRICS
    try:
        with open(path, newline="") as handle:
            return list(csv.DictReader(handle))
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise RunFolderError(f"cannot read {path}: {error}") from None


def count_metrics_rows(folder: Path) -> int:
    """Rows in ``metrics.csv`` (0 when there is none); cheap, for progress polls."""
    try:
        with open(Path(folder) / METRICS, newline="") as handle:
            return max(sum(1 for _ in handle) - 1, 0)
    except (FileNotFoundError, OSError):
        return 0


# --- the lock ------------------------------------------------------------------------------------------


class FolderLock:
    """An exclusive ``flock`` on ``<folder>/.lock``, held until :meth:`release` (or the process ends).

    The lock file holds the holder's pid, for the message another command gets. ``flock`` is
    advisory and per open file: it keeps safe-suite commands apart, on one machine; see the
    README for network file systems.
    """

    def __init__(self, folder: Path, what: str = "run folder") -> None:
        self.folder = Path(folder)
        path = self.folder / LOCK
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as error:
            raise RunFolderError(f"cannot create the lock {path}: {error.strerror or error}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise FolderLocked(f"{self.folder} is in use by another safe-suite command (pid {holder}); "
                                   f"wait for it to end or stop it, or choose another --out") from None
            raise RunFolderError(f"cannot lock {path}: {error.strerror or error}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd: Optional[int] = fd
        self.what = what

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
            except OSError:
                pass
            os.close(self._fd)  # closing the last descriptor releases the flock
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


# --- the run folder ----------------------------------------------------------------------------------


class RunFolder:
    """One run's folder: every read and write of its files (the formats in the module docstring)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    # paths
    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def output_policy_path(self) -> Path:
        return self.path / OUTPUT_POLICY

    @property
    def error_path(self) -> Path:
        return self.path / ERROR

    def has_checkpoint(self) -> bool:
        return self.checkpoint_path.is_file()

    def check_usable(self) -> None:
        """RunFolderError when the path cannot be a run folder (an existing file, say)."""
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderError(f"--out {self.path} is an existing file; expected a folder (new or a run folder)")

    def lock(self) -> FolderLock:
        self.check_usable()
        return FolderLock(self.path)

    # writing a run
    def start(self, config: TrainConfig) -> Manifest:
        """Record the config and the manifest at the start (or resume) of a run; returns the manifest.

        The caller has checked the settings against the checkpoint's (``config_differences``). A
        folder that already holds a manifest keeps its history (``finished_at``). Temporary files
        left by a process killed mid-write are removed (the caller holds the lock).
        """
        for stale in self.path.glob(".*.tmp"):
            stale.unlink(missing_ok=True)
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            manifest = read_manifest(self.path)
        except FileNotFoundError:
            manifest = Manifest(fingerprint(config))
        manifest.fingerprint = fingerprint(config)  # the caller compared the settings with the checkpoint's
        manifest.finished = False
        manifest.config_sha256 = manifest.metrics_sha256 = ""
        atomic_write_text(self.path / CONFIG, json.dumps(config.to_json_dict(), indent=2) + "\n")
        write_manifest(self.path, manifest)
        return manifest

    def commit(self, checkpoint: Mapping[str, Any], output_policy: Optional[Mapping[str, Any]],
               write_output_policy: bool) -> None:
        """Commit one iteration: the checkpoint first (the commit point), then what follows from it."""
        save_torch_file(self.checkpoint_path, dict(checkpoint))
        self.write_derived(checkpoint["metrics"], output_policy if write_output_policy else None)

    def write_derived(self, metrics: Sequence[Mapping[str, Any]], output_policy: Optional[Mapping[str, Any]]) -> None:
        """``policy_out.pt`` (when given) and ``metrics.csv``, as the checkpoint holds them."""
        if output_policy is not None:
            save_torch_file(self.output_policy_path, dict(output_policy))
        atomic_write_text(self.path / METRICS, metrics_text(metrics))

    def finish(self, manifest: Manifest, iterations: int) -> None:
        """Mark the run finished at ``iterations``, with the checksums of its final config and metrics."""
        if not manifest.finished_at or manifest.finished_at[-1] != iterations:
            manifest.finished_at.append(iterations)
        manifest.finished = True
        manifest.config_sha256 = _sha256_of(self.path / CONFIG)
        manifest.metrics_sha256 = _sha256_of(self.path / METRICS)
        write_manifest(self.path, manifest)

    def load_checkpoint(self) -> dict:
        data = load_torch_file(self.checkpoint_path)
        if not isinstance(data, dict) or data.get("kind") != "checkpoint":
            raise CorruptFile(f"{self.checkpoint_path} is not a safe-suite checkpoint")
        return data

    def write_error(self, message: str, details: str) -> None:
        """``error.txt``: the one-line message, then the details (a traceback)."""
        atomic_write_text(self.error_path, message + "\n\n" + details)

    def clear_error(self) -> None:
        self.error_path.unlink(missing_ok=True)

    def read_error(self) -> str:
        """The first line of ``error.txt``, or '' when the run has not failed."""
        try:
            return self.error_path.read_text(errors="replace").splitlines()[0]
        except (OSError, IndexError):
            return ""

    def clear(self) -> None:
        """Remove the run's files (``--overwrite``), keeping the folder and its lock."""
        for name in (CONFIG, MANIFEST, CHECKPOINT, OUTPUT_POLICY, METRICS, ERROR):
            (self.path / name).unlink(missing_ok=True)
        for stale in self.path.glob("nonfinite_iteration_*.pt"):
            stale.unlink()

    # reading a run
    def inspect(self, asked: Optional[TrainConfig] = None) -> "RunStatus":
        """What the folder holds, without torch: see :class:`RunStatus`."""
        return inspect_run(self.path, asked)


@dataclass
class RunStatus:
    """A run folder as ``bench`` and ``report`` see it.

    ``state``: ``"new"`` (no run yet), ``"finished"`` (every iteration committed, checksums intact),
    ``"unfinished"`` (resumable), ``"failed"`` (``error.txt``), ``"broken"`` (a file missing,
    unreadable or changed since the run finished; ``reason`` says which).
    """

    path: Path
    state: str
    reason: str = ""
    config: Optional[TrainConfig] = None
    rows: int = 0
    extended_from: Optional[int] = None

    @property
    def counted(self) -> bool:
        return self.state == "finished"


def inspect_run(folder: Path, asked: Optional[TrainConfig] = None) -> RunStatus:
    """Classify a run folder (see :class:`RunStatus`); ``asked`` is the config a bench plans for it."""
    folder = Path(folder)
    present = [name for name in (CONFIG, MANIFEST, CHECKPOINT, METRICS) if (folder / name).exists()]
    if not present:
        error = RunFolder(folder).read_error()
        if error:
            return RunStatus(folder, "failed", f"failed before its first checkpoint: {error}")
        return RunStatus(folder, "new")
    try:
        stored, config = _read_config_data(folder)
    except FileNotFoundError:
        return RunStatus(folder, "broken", f"{CONFIG} is missing")
    except ConfigError as error:
        return RunStatus(folder, "broken", str(error))
    try:
        manifest = read_manifest(folder)
    except FileNotFoundError:
        return RunStatus(folder, "broken", f"{MANIFEST} is missing (a folder of an older safe-suite?)", config)
    except RunFolderError as error:
        return RunStatus(folder, "broken", str(error), config)
    if manifest.fingerprint != fingerprint(stored):
        return RunStatus(folder, "broken", f"{CONFIG} does not match the fingerprint in {MANIFEST}", config)
    if asked is not None and config.iterations < asked.iterations:
        # A finished run asked for more iterations: resumable (it is being extended).
        rows = count_metrics_rows(folder)
        return RunStatus(folder, "unfinished", f"{rows}/{asked.iterations} iterations (extending)", config, rows)
    error = RunFolder(folder).read_error()
    if error:
        return RunStatus(folder, "failed", error, config, count_metrics_rows(folder))
    try:
        rows = len(read_metrics(folder))
    except FileNotFoundError:
        return RunStatus(folder, "unfinished", f"no {METRICS} yet", config)
    except RunFolderError as error:
        return RunStatus(folder, "broken", str(error), config)
    if not manifest.finished or rows < config.iterations:
        return RunStatus(folder, "unfinished", f"{rows}/{config.iterations} iterations", config, rows)
    if manifest.config_sha256 != _sha256_of(folder / CONFIG) or manifest.metrics_sha256 != _sha256_of(folder / METRICS):
        return RunStatus(folder, "broken", f"{CONFIG} or {METRICS} changed after the run finished "
                                           f"(their sha256 differ from {MANIFEST})", config, rows)
    if rows != config.iterations:
        return RunStatus(folder, "broken", f"{METRICS} has {rows} rows for {config.iterations} iterations",
                         config, rows)
    return RunStatus(folder, "finished", "", config, rows, manifest.extended_from)


def next_free_path(path: Path) -> Path:
    """``path`` if nothing is there, else ``stem-2.suffix``, ``stem-3.suffix``, ...: never overwrite."""
    path = Path(path)
    if not path.exists():
        return path
    for k in range(2, 10_000):
        candidate = path.with_name(f"{path.stem}-{k}{path.suffix}")
        if not candidate.exists():
            return candidate
    raise RunFolderError(f"too many files beside {path}; move some away")


__all__ = [
    "CHECKPOINT", "CONFIG", "ERROR", "LOCK", "MANIFEST", "METRICS", "OUTPUT_POLICY",
    "ConfigError", "CorruptFile", "FolderLock", "FolderLocked", "Manifest", "RunFolder", "RunFolderError",
    "RunStatus", "atomic_write", "atomic_write_text", "check_suite_env_id",
    "config_differences", "config_from_data", "count_metrics_rows", "fingerprint", "inspect_run",
    "load_torch_file", "metrics_text", "next_free_path", "read_config", "read_manifest", "read_metrics",
    "save_torch_file", "write_manifest",
]
