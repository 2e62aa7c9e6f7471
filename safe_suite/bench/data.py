"""Reading a bench folder: which run folders are counted, and their numbers, from the folder alone.

Every number comes from the run folders (``<env>/<variant>/seed_<k>/``, read through
``algos.run_folder``, never with torch), so ``safe-suite report DIR`` rebuilds exactly what
``safe-suite bench`` printed.

**What is counted.** A run folder is counted when ``run_folder.inspect_run`` finds it finished
(every iteration committed, ``run.json`` says so and the checksums of ``config.json`` and
``metrics.csv`` still match) and its config names the env, seed, algorithm and swept settings of
its path. Every other folder is listed under *not counted*, with its state and the reason:
``new`` (empty), ``unfinished``, ``failed`` (``error.txt``), ``broken`` (a file missing, unreadable or
changed) or ``misplaced`` (at the wrong depth, not named ``seed_<int>``, or holding another run's
config). Every directory under the bench folder is in exactly one of the two lists; a failed or
unfinished run never enters the table, so it is never counted feasible. A run whose
``--iterations`` was raised after it finished (extended) is counted, and the report says so.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Optional, Sequence

import numpy as np

from algos.config import ConfigError, TrainConfig, apply_overrides
from algos.run_folder import (
    CHECKPOINT,
    CONFIG,
    ERROR,
    MANIFEST,
    METRICS,
    RunFolderError,
    inspect_run,
    read_metrics,
)

SEED_FOLDER = re.compile(r"seed_(\d+)")
RUN_FILES = (CONFIG, MANIFEST, CHECKPOINT, METRICS, ERROR)
"""Files whose presence makes a folder a run folder (to tell a misplaced run from a stray folder)."""


class NothingToReport(FileNotFoundError):
    """A bench folder without one counted run; ``not_counted`` lists what it holds instead."""

    def __init__(self, message: str, not_counted: Sequence["NotCounted"] = ()) -> None:
        super().__init__(message)
        self.not_counted = list(not_counted)


@dataclass
class RunData:
    """One counted run folder, read back."""

    env_id: str
    variant: str
    seed: int
    path: Path
    cost_names: tuple[str, ...]
    cost_limits: tuple[float, ...]
    env_steps: np.ndarray
    returns: np.ndarray
    costs: np.ndarray  # (iterations, p)
    wall_time: float
    config: dict[str, Any] = field(default_factory=dict)  # the run's config.json
    extended_from: Optional[int] = None
    """The iterations the run first finished with, when ``--iterations`` was raised later."""

    @property
    def algo(self) -> str:
        """The run's algorithm: its config's ``algo`` (a variant name such as ``ppo-lag-eta=2`` holds dashes)."""
        algo = self.config.get("algo")
        return algo if isinstance(algo, str) and algo else self.variant.split("-", 1)[0]

    @property
    def label(self) -> str:
        """``<env>/<variant>/seed_<k>``, the run's path in its bench folder."""
        return f"{self.env_id}/{self.variant}/seed_{self.seed}"


@dataclass
class NotCounted:
    """A folder under the bench folder that the table leaves out, and why."""

    label: str
    """Its path relative to the bench folder, e.g. ``SafeCartPole-v0/crpo/seed_0``."""
    state: str
    """``new``, ``unfinished``, ``failed``, ``broken`` (as ``run_folder.RunStatus``) or ``misplaced``."""
    reason: str
    path: Path


class BenchContents(NamedTuple):
    """Every directory of a bench folder: the counted runs, and the rest with their reasons."""

    runs: list[RunData]
    not_counted: list[NotCounted]


# --- reading a bench folder -------------------------------------------------------------------------


class _NotCountable(Exception):
    def __init__(self, state: str, reason: str) -> None:
        super().__init__(reason)
        self.state, self.reason = state, reason


def _bare_env_id(env_id: str) -> str:
    return env_id[len("safe_suite:"):] if env_id.startswith("safe_suite:") else env_id


def _placement_problem(config: TrainConfig, env_id: str, variant: str, seed: int) -> str:
    """What ``config`` says that its path ``<env_id>/<variant>/seed_<seed>`` does not; '' when they agree."""
    problems = []
    if _bare_env_id(config.env_id) != _bare_env_id(env_id):
        problems.append(f"env_id {config.env_id!r}")
    if config.seed != seed:
        problems.append(f"seed {config.seed}")
    if variant != config.algo and not variant.startswith(config.algo + "-"):
        problems.append(f"algo {config.algo!r}")
    else:
        # The swept settings in the variant's name; "none" unsets a field that train then resolves.
        named = {k: v for k, v in variant_settings(variant).items() if v.strip().lower() not in ("none", "null", "")}
        try:
            expected = apply_overrides(config, [f"{k}={v}" for k, v in named.items()])
        except ConfigError as error:
            return f"its variant name sets what no run config has ({error})"
        problems += [f"{k} {getattr(config, k)!r}" for k in named if getattr(expected, k) != getattr(config, k)]
    if not problems:
        return ""
    return (f"{CONFIG} holds {', '.join(problems)}, which its path does not say (a run copied or moved "
            f"here?); move it to <env>/<variant>/seed_<k>/ of its own settings")


def _read_run(path: Path, env_id: str, variant: str, seed: int) -> RunData:
    """A counted run's data; _NotCountable with the state and reason otherwise."""
    try:
        status = inspect_run(path)
    except (OSError, RunFolderError, ConfigError) as error:
        raise _NotCountable("broken", f"cannot read it: {error}") from None
    if status.state != "finished":
        reason = status.reason or ("empty: the run has not started" if status.state == "new" else status.state)
        raise _NotCountable(status.state, reason)
    config = status.config
    assert config is not None  # a finished run has its config
    problem = _placement_problem(config, env_id, variant, seed)
    if problem:
        raise _NotCountable("misplaced", problem)
    try:
        rows = read_metrics(path)
    except (OSError, RunFolderError) as error:
        raise _NotCountable("broken", str(error)) from None
    if not rows:
        raise _NotCountable("broken", f"{METRICS} has no rows (a run of 0 iterations has nothing to report)")
    columns = list(rows[0])
    missing = [c for c in ("env_steps", "wall_time", "return") if c not in columns]
    cost_names = tuple(column[len("cost_"):] for column in columns if column.startswith("cost_"))
    if missing or not cost_names:
        missing += [] if cost_names else ["cost_<name>"]
        raise _NotCountable("broken", f"{METRICS} lacks the column(s) {', '.join(missing)}")
    if config.cost_limits is None:  # train writes them resolved; NaN: never feasible
        limits = (float("nan"),) * len(cost_names)
    elif len(config.cost_limits) != len(cost_names):
        raise _NotCountable("broken", f"{CONFIG} has {len(config.cost_limits)} cost_limits for the "
                                      f"{len(cost_names)} cost columns of {METRICS}")
    else:
        limits = tuple(float(d) for d in config.cost_limits)

    def column(name: str) -> np.ndarray:
        values = []
        for number, row in enumerate(rows, start=1):
            try:
                values.append(float(row[name]))
            except (TypeError, ValueError):
                raise _NotCountable("broken", f"{METRICS} row {number}: {name} is {row[name]!r}, not a number") from None
        return np.array(values)

    costs = np.column_stack([column(f"cost_{name}") for name in cost_names])
    return RunData(
        env_id=env_id, variant=variant, seed=seed, path=path, cost_names=cost_names, cost_limits=limits,
        env_steps=column("env_steps"), returns=column("return"), costs=costs,
        wall_time=float(column("wall_time")[-1]), config=config.to_json_dict(), extended_from=status.extended_from,
    )


def _listing(path: Path) -> tuple[list[Path], list[str]]:
    """(sub-folders, run file names) of ``path``, hidden entries left out; OSError when unreadable."""
    folders, run_files = [], []
    for entry in sorted(path.iterdir()):
        if entry.name.startswith("."):
            continue  # .lock, temporary files, .ray_bench_token
        if entry.is_dir():
            folders.append(entry)
        elif entry.name in RUN_FILES:
            run_files.append(entry.name)
    return folders, run_files


def load_bench(folder: str | os.PathLike) -> BenchContents:
    """Every directory under ``folder``: the counted runs (``<env>/<variant>/seed_<k>/``, finished and
    intact, in env, variant, seed order) and the rest as :class:`NotCounted`, each in exactly one list.

    Files beside the run folders (``summary.json``, the figures) are the report's own and ignored;
    so are hidden entries. Nothing here imports torch.
    """
    root = Path(folder)
    runs: list[RunData] = []
    not_counted: list[NotCounted] = []
    layout = "<env>/<variant>/seed_<k>/"

    def skip(path: Path, state: str, reason: str) -> None:
        label = path.relative_to(root).as_posix() if path != root else "."
        not_counted.append(NotCounted(label, state, reason, path))

    def walk(path: Path, depth: int) -> None:
        """``path`` at ``depth`` (0 the bench folder, 1 an env, 2 a variant, 3 a seed)."""
        if depth == 3:
            match = SEED_FOLDER.fullmatch(path.name)
            if not match:
                skip(path, "misplaced", f"not named seed_<int>; run folders are {layout}")
                return
            try:
                runs.append(_read_run(path, path.parent.parent.name, path.parent.name, int(match.group(1))))
            except _NotCountable as problem:
                skip(path, problem.state, problem.reason)
            return
        try:
            children, run_files = _listing(path)
        except OSError as error:
            skip(path, "broken", f"cannot list it: {error.strerror or error}")
            return
        if run_files:
            what = "the bench folder" if depth == 0 else "this folder"
            hint = " (a training run's folder? report reads a bench folder)" if depth == 0 else ""
            skip(path, "misplaced", f"{', '.join(run_files)} directly in {what}{hint}; run folders are {layout}")
        elif depth > 0 and not children:
            skip(path, "misplaced", f"an empty folder; run folders are {layout}")
        for child in children:
            if depth < 2 and SEED_FOLDER.fullmatch(child.name):
                skip(child, "misplaced", f"a seed folder at depth {depth + 1}; run folders are {layout}")
            else:
                walk(child, depth + 1)

    walk(root, 0)
    runs.sort(key=lambda r: (r.env_id, r.variant, r.seed))
    not_counted.sort(key=lambda n: n.label)
    return BenchContents(runs, not_counted)


def variant_settings(variant: str) -> dict[str, str]:
    """The swept settings of a variant name: ``crpo-eta=2`` -> {"eta": "2"}."""
    settings = {}
    for part in re.split(r"-(?=[A-Za-z_]\w*=)", variant)[1:]:  # a value such as 1e-4 keeps its '-'
        key, _, value = part.partition("=")
        settings[key] = value
    return settings
