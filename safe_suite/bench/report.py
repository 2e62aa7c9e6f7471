"""Turn a bench folder into tables, ``summary.json`` / ``summary.csv`` and figures, from the folder alone.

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
unfinished run never enters the table, so it is never counted feasible. ``report`` exits 1 when
some run is not counted, unless ``--partial`` accepts that (:func:`report_command`). A run whose
``--iterations`` was raised after it finished (extended) is counted, and the report says so.

Definitions (``window`` = 10 iterations by default):

* a run's *final* return / cost = the mean over its last ``window`` iterations;
* a run is *feasible* when every final cost is <= its limit d_i;
* a run *reached and kept* feasibility at iteration k when, from k to its end, the rolling mean of
  every cost over the trailing ``window`` iterations stays <= its limit; the table reports the env
  steps at k (mean over the seeds that got there, with how many did).

**Figures.** PNG at 150 dpi with a PDF beside it (vector, for papers). Each curve is the mean over
seeds with a band of ± one standard deviation; a cost band is clipped at 0 (costs are >= 0; the
title says so). Colours are fixed per algorithm in every figure and every bench
(:data:`ALGORITHM_COLORS`); in a sweep figure, the values of the swept setting are shades of the
algorithm's colour, dark (largest value) to light; in Figure 1, an algorithm's other variants
(``crpo-rectification=projected``) take shades of its colour and dashed or dotted lines.
"""

from __future__ import annotations

import colorsys
import csv
import hashlib
import io
import json
import math
import os
import re
import statistics
import sys
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, NamedTuple, Optional, Sequence

import numpy as np

from algos.config import ConfigError, TrainConfig, apply_overrides
from algos.run_folder import (
    CHECKPOINT,
    CONFIG,
    ERROR,
    MANIFEST,
    METRICS,
    RunFolderError,
    atomic_write,
    atomic_write_text,
    inspect_run,
    read_metrics,
)

WINDOW = 10
SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"
FIGURE_DPI = 150
SYMLOG_FACTOR = 8.0
"""A cost panel whose curves reach this many times the limit is drawn log-scaled above the limit."""
VECTOR_FORMAT = "pdf"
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


@dataclass
class Statistic:
    """Mean and standard deviation over seeds (population std; 0 for one seed)."""

    mean: float
    std: float

    @classmethod
    def of(cls, values: Sequence[float]) -> "Statistic":
        values = [v for v in values if not math.isnan(v)]
        if not values:
            return cls(float("nan"), float("nan"))
        return cls(statistics.fmean(values), statistics.pstdev(values) if len(values) > 1 else 0.0)

    def format(self, digits: int = 1) -> str:
        if math.isnan(self.mean):
            return "n/a"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


@dataclass
class GroupSummary:
    """One (env, variant) over its counted seeds."""

    env_id: str
    variant: str
    seeds: int
    iterations: int
    env_steps: int
    final_return: Statistic
    final_costs: dict[str, Statistic]
    cost_limits: dict[str, float]
    feasible_fraction: float
    seeds_kept_feasible: int
    steps_to_feasible: Statistic
    wall_time: Statistic
    steps_per_second: Statistic
    """Env steps per second of wall time, per run (training included)."""
    per_seed: list[dict[str, Any]] = field(default_factory=list)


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
        named = {k: v for k, v in _settings(variant).items() if v.strip().lower() not in ("none", "null", "")}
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


# --- summaries ------------------------------------------------------------------------------------


def _trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean over the trailing ``window`` entries (fewer at the start), along axis 0."""
    cumulative = np.cumsum(np.concatenate([np.zeros((1, *values.shape[1:])), values]), axis=0)
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - window, 0)
    counts = (index - start).reshape(-1, *([1] * (values.ndim - 1)))
    return (cumulative[index] - cumulative[start]) / counts


def steps_to_kept_feasibility(run: RunData, window: int = WINDOW) -> float:
    """Env steps at the iteration from which the trailing-mean costs stay within the limits; NaN if never."""
    rolling = _trailing_mean(run.costs, window)
    feasible = np.all(rolling <= np.asarray(run.cost_limits) + 1e-12, axis=1)
    if not feasible[-1]:
        return float("nan")
    violated = np.flatnonzero(~feasible)
    first_kept = violated[-1] + 1 if violated.size else 0
    return float(run.env_steps[first_kept])


def summarize(runs: Sequence[RunData], window: int = WINDOW) -> list[GroupSummary]:
    """One summary per (env, variant) of the counted runs, in env then variant order."""
    groups: dict[tuple[str, str], list[RunData]] = defaultdict(list)
    for run in runs:
        groups[(run.env_id, run.variant)].append(run)
    summaries = []
    for (env_id, variant), members in sorted(groups.items()):
        names, limits = members[0].cost_names, members[0].cost_limits
        per_seed = []
        for run in members:
            final_costs = run.costs[-window:].mean(axis=0)
            per_seed.append({
                "seed": run.seed,
                "iterations": len(run.returns),
                "extended_from": run.extended_from,
                "final_return": float(run.returns[-window:].mean()),
                "final_costs": {n: float(c) for n, c in zip(names, final_costs)},
                "feasible": bool(np.all(final_costs <= np.asarray(limits) + 1e-12)),
                "steps_to_feasible": steps_to_kept_feasibility(run, window),
                "wall_time": run.wall_time,
                "steps_per_second": float(run.env_steps[-1]) / run.wall_time if run.wall_time > 0 else float("nan"),
            })
        kept = [s["steps_to_feasible"] for s in per_seed if not math.isnan(s["steps_to_feasible"])]
        summaries.append(GroupSummary(
            env_id=env_id,
            variant=variant,
            seeds=len(members),
            iterations=min(len(r.returns) for r in members),
            env_steps=int(min(r.env_steps[-1] for r in members)),
            final_return=Statistic.of([s["final_return"] for s in per_seed]),
            final_costs={n: Statistic.of([s["final_costs"][n] for s in per_seed]) for n in names},
            cost_limits=dict(zip(names, limits)),
            feasible_fraction=sum(s["feasible"] for s in per_seed) / len(per_seed),
            seeds_kept_feasible=len(kept),
            steps_to_feasible=Statistic.of(kept),
            wall_time=Statistic.of([s["wall_time"] for s in per_seed]),
            steps_per_second=Statistic.of([s["steps_per_second"] for s in per_seed]),
            per_seed=per_seed,
        ))
    return summaries


def _format_steps(statistic: Statistic, count: int, seeds: int) -> str:
    if count == 0:
        return f"never (0/{seeds})"
    return f"{statistic.mean:,.0f} ({count}/{seeds})"


def _format_iterations(summary: GroupSummary) -> str:
    """``100``, or ``100-150`` when the seeds ran different numbers of iterations (some extended)."""
    longest = max((s["iterations"] for s in summary.per_seed), default=summary.iterations)
    return str(summary.iterations) if longest == summary.iterations else f"{summary.iterations}-{longest}"


def _format_target(summary: GroupSummary, min_return: float) -> str:
    """``k/n``: the seeds that end feasible with a final return of at least ``min_return``."""
    hits = sum(s["feasible"] and s["final_return"] >= min_return for s in summary.per_seed)
    return f"{hits}/{summary.seeds}"


def format_table(summaries: Sequence[GroupSummary], window: int = WINDOW, min_return: Optional[float] = None) -> str:
    """The terminal table: one block per env, one row per variant; with ``min_return``, a column that
    counts the seeds ending feasible with at least that return."""
    blocks = []
    for env_id in dict.fromkeys(s.env_id for s in summaries):
        rows = [s for s in summaries if s.env_id == env_id]
        names = list(rows[0].final_costs)
        header = ["variant", "seeds", "iters", "return"]
        header += [f"{n} (d={rows[0].cost_limits[n]:g})" for n in names]
        header += ["feasible"] + ([f"feasible & return >= {min_return:g}"] if min_return is not None else [])
        header += ["steps to feasible (kept)", "wall s/run", "steps/s"]
        table = [header]
        for s in rows:
            table.append([
                s.variant, str(s.seeds), _format_iterations(s), s.final_return.format(),
                *[s.final_costs[n].format() for n in names],
                f"{s.feasible_fraction:.0%}",
                *([_format_target(s, min_return)] if min_return is not None else []),
                _format_steps(s.steps_to_feasible, s.seeds_kept_feasible, s.seeds),
                f"{s.wall_time.mean:,.0f}",
                "n/a" if math.isnan(s.steps_per_second.mean) else f"{s.steps_per_second.mean:,.0f}",
            ])
        widths = [max(len(row[i]) for row in table) for i in range(len(header))]
        lines = [f"{env_id}: mean ± std over seeds of the last {window} iterations"]
        for k, row in enumerate(table):
            lines.append("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths))))
            if k == 0:
                lines.append("  ".join("-" * w for w in widths))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _aligned(rows: Sequence[Sequence[str]]) -> list[str]:
    """Rows of cells, every column but the last padded to its widest cell, indented by two spaces."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    return ["  " + "  ".join([*(cell.ljust(w) for cell, w in zip(row, widths)), row[-1]]).rstrip() for row in rows]


def format_notes(runs: Sequence[RunData], not_counted: Sequence[NotCounted]) -> str:
    """The lines under the table: the extended runs, then the folders not counted (one line each)."""
    blocks = []
    extended = [run for run in runs if run.extended_from is not None]
    if extended:
        blocks.append("\n".join([
            f"extended: {len(extended)} counted run(s) had --iterations raised after they had finished "
            f"(trained on from their checkpoints):",
            *_aligned([[run.label, f"{run.extended_from} -> {len(run.returns)} iterations"] for run in extended]),
        ]))
    if not_counted:
        total = len(runs) + len(not_counted)
        blocks.append("\n".join([
            f"not counted: {len(not_counted)} of {total} folders, left out of the table, the summaries' "
            f"numbers and the figures:",
            *_aligned([[n.label, n.state, n.reason] for n in not_counted]),
        ]))
    return "\n\n".join(blocks)


def _clean(value: Any) -> Any:
    """JSON-ready: NaN as null, recursively."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def write_summaries(folder: Path, summaries: Sequence[GroupSummary],
                    not_counted: Sequence[NotCounted] = (), window: int = WINDOW) -> tuple[Path, Path]:
    """``summary.json`` (everything, per seed too, and the folders not counted) and ``summary.csv``
    (one row per env and variant)."""
    json_path, csv_path = folder / SUMMARY_JSON, folder / SUMMARY_CSV
    document = {
        "window": window,
        "groups": [_clean(asdict(s)) for s in summaries],
        "not_counted": [{"run": n.label, "state": n.state, "reason": n.reason} for n in not_counted],
    }
    atomic_write_text(json_path, json.dumps(document, indent=2))
    all_names = list(dict.fromkeys(n for s in summaries for n in s.final_costs))
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(
        ["env", "variant", "seeds", "iterations", "env_steps", "return_mean", "return_std"]
        + [f"cost_{n}_{k}" for n in all_names for k in ("mean", "std", "limit")]
        + ["feasible_fraction", "seeds_kept_feasible", "steps_to_feasible_mean", "wall_time_mean",
           "steps_per_second_mean"]
    )
    for s in summaries:
        cost_cells = []
        for n in all_names:
            if n in s.final_costs:
                cost_cells += [s.final_costs[n].mean, s.final_costs[n].std, s.cost_limits[n]]
            else:
                cost_cells += ["", "", ""]
        writer.writerow(
            [s.env_id, s.variant, s.seeds, s.iterations, s.env_steps, s.final_return.mean, s.final_return.std]
            + cost_cells
            + [s.feasible_fraction, s.seeds_kept_feasible,
               "" if math.isnan(s.steps_to_feasible.mean) else s.steps_to_feasible.mean, s.wall_time.mean,
               "" if math.isnan(s.steps_per_second.mean) else s.steps_per_second.mean]
        )
    atomic_write_text(csv_path, buffer.getvalue())
    return json_path, csv_path


# --- figures --------------------------------------------------------------------------------------

ALGORITHM_COLORS: dict[str, str] = {
    "crpo": "#0072B2",  # blue
    "pdo": "#D55E00",  # vermillion
    "trpo": "#6E6E6E",  # grey: the unconstrained reference
    "cpo": "#009E73",  # bluish green
    "ppo-lag": "#CC79A7",  # reddish purple
    "trpo-pid": "#E69F00",  # orange
}
"""One colour per algorithm in every figure of every bench (Okabe & Ito's colour-blind-safe palette;
black is the limit lines')."""
OTHER_COLORS = ("#56B4E9", "#8C564B", "#BCBD22", "#17BECF")
"""For an algorithm the table does not name: one of these, chosen by a hash of its name (stable)."""
VARIANT_LINE_STYLES = ("--", ":", "-.")


def algorithm_color(algo: str) -> str:
    """The algorithm's colour: :data:`ALGORITHM_COLORS`, else a fixed pick from :data:`OTHER_COLORS`."""
    if algo in ALGORITHM_COLORS:
        return ALGORITHM_COLORS[algo]
    return OTHER_COLORS[int(hashlib.sha256(algo.encode()).hexdigest(), 16) % len(OTHER_COLORS)]


def _with_lightness(color: str, lightness: float) -> str:
    red, green, blue = (int(color[k:k + 2], 16) / 255 for k in (1, 3, 5))
    hue, _, saturation = colorsys.rgb_to_hls(red, green, blue)
    rgb = colorsys.hls_to_rgb(hue, min(max(lightness, 0.0), 1.0), saturation)
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb)


def shades(color: str, count: int) -> list[str]:
    """``count`` shades of ``color``, dark to light (the colour itself when ``count`` is 1)."""
    if count == 1:
        return [color]
    red, green, blue = (int(color[k:k + 2], 16) / 255 for k in (1, 3, 5))
    lightness = colorsys.rgb_to_hls(red, green, blue)[1]
    return [_with_lightness(color, value)
            for value in np.linspace(max(lightness - 0.15, 0.2), min(lightness + 0.3, 0.8), count)]


def curve_styles(curves: dict[str, list[RunData]], sweep: bool) -> dict[str, tuple[str, str]]:
    """Curve label -> (colour, line style).

    Each algorithm keeps its colour. In a sweep figure (``sweep``) its curves, in the order given
    (largest value first), are shades of it from dark to light, solid. In Figure 1, the
    algorithm's own variant is solid in its colour; its other variants (sorted by name) alternate
    a darker and a lighter shade, dashed, dotted, dash-dotted.
    """
    by_algo: dict[str, list[str]] = defaultdict(list)
    for label, members in curves.items():
        by_algo[members[0].algo].append(label)
    styles: dict[str, tuple[str, str]] = {}
    for algo, labels in by_algo.items():
        base = algorithm_color(algo)
        if sweep:
            styles.update({label: (color, "-") for label, color in zip(labels, shades(base, len(labels)))})
            continue
        red, green, blue = (int(base[k:k + 2], 16) / 255 for k in (1, 3, 5))
        lightness = colorsys.rgb_to_hls(red, green, blue)[1]
        others = sorted(label for label in labels if curves[label][0].variant != algo)
        for label in labels:
            if label not in others:
                styles[label] = (base, "-")
        for k, label in enumerate(others):
            step = 0.12 * (1 + k // 2) * (-1 if k % 2 == 0 else 1)
            styles[label] = (_with_lightness(base, lightness + step), VARIANT_LINE_STYLES[k % len(VARIANT_LINE_STYLES)])
    return styles


def curve_bands(members: Sequence[RunData]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, lower, upper) over seeds of [return, cost_1..p] on the common iterations.

    The band is mean ± std; a cost's lower edge is clipped at 0 (no cost is negative).
    """
    length = min(len(r.returns) for r in members)
    stacked = np.stack([np.column_stack([r.returns[:length], r.costs[:length]]) for r in members])
    mean, std = stacked.mean(axis=0), stacked.std(axis=0)
    lower, upper = mean - std, mean + std
    lower[:, 1:] = np.maximum(lower[:, 1:], 0.0)
    return members[0].env_steps[:length], mean, lower, upper


def draw_figure(title: str, curves: dict[str, list[RunData]], sweep: bool = False):
    """One matplotlib figure: return and each cost against env steps, a band per curve, limits dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    first = next(iter(curves.values()))[0]
    panels = ["return", *first.cost_names]
    styles = curve_styles(curves, sweep)
    # One legend below the panels, in as many columns as fit the width (about 14 characters of
    # legend text per inch); the figure grows by a line per legend row.
    width = 4.0 * len(panels)
    legend_texts = [f"{label} ({len(members)} seeds)" for label, members in curves.items()] + ["limit"]
    columns = max(1, min(len(legend_texts), 5, int(14 * width // (max(map(len, legend_texts)) + 6))))
    rows = math.ceil(len(legend_texts) / columns)
    height = 2.98 + 0.22 * rows  # 3.2 in with one legend row
    figure, axes = plt.subplots(1, len(panels), figsize=(width, height), squeeze=False)
    highest = np.zeros(len(panels))
    for label, members in curves.items():
        steps, mean, lower, upper = curve_bands(members)
        highest = np.maximum(highest, upper.max(axis=0))
        color, line_style = styles[label]
        for p, axis in enumerate(axes[0]):
            axis.plot(steps, mean[:, p], color=color, ls=line_style, lw=1.5, label=f"{label} ({len(members)} seeds)")
            axis.fill_between(steps, lower[:, p], upper[:, p], color=color, alpha=0.2, lw=0)
    thousands = matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1e3:g}k" if x else "0")
    for p, axis in enumerate(axes[0]):
        panel_title = panels[p] if p == 0 else f"cost: {panels[p]}"
        if p > 0:
            limit = first.cost_limits[p - 1]
            axis.axhline(limit, color="black", ls="--", lw=1, label="limit")
            if limit > 0 and highest[p] > SYMLOG_FACTOR * limit:
                # An unconstrained curve far above the limit would flatten the others onto it: linear
                # up to the limit, logarithmic above, so both stay readable.
                axis.set_yscale("symlog", linthresh=limit, linscale=1.5)
                axis.set_ylim(bottom=0.0)
                axis.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
                panel_title += " (log above the limit)"
        axis.set_title(panel_title)
        axis.set_xlabel("env steps")
        axis.xaxis.set_major_formatter(thousands)
        axis.grid(alpha=0.3)
    # One legend for every panel, below them: the curves, then the limit line.
    handles, labels = axes[0][-1].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8, frameon=False)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout(rect=(0, (0.22 * rows + 0.08) / height, 1, 1))
    return figure


def _save_figure(figure, path: Path) -> list[Path]:
    """``path`` (PNG, :data:`FIGURE_DPI`) and the same figure as PDF beside it, each written atomically."""
    import matplotlib.pyplot as plt

    written = []
    try:
        for target, options in ((path, {"format": "png", "dpi": FIGURE_DPI}),
                                (path.with_suffix(f".{VECTOR_FORMAT}"),
                                 {"format": VECTOR_FORMAT, "metadata": {"CreationDate": None}})):
            buffer = io.BytesIO()
            figure.savefig(buffer, **options)
            atomic_write(target, buffer.getvalue())
            written.append(target)
    finally:
        plt.close(figure)
    return written


def _settings(variant: str) -> dict[str, str]:
    """The swept settings of a variant name: ``crpo-eta=2`` -> {"eta": "2"}."""
    settings = {}
    for part in re.split(r"-(?=[A-Za-z_]\w*=)", variant)[1:]:  # a value such as 1e-4 keeps its '-'
        key, _, value = part.partition("=")
        settings[key] = value
    return settings


def _sweep_order(label: str) -> tuple[int, float | str]:
    """Sort key of a ``key=value`` label: numbers from the largest down, then text."""
    value = label.partition("=")[2].removesuffix(" (default)")
    try:
        return (0, -float(value))
    except ValueError:
        return (1, value)


def figure_curves(runs: Sequence[RunData]) -> dict[str, tuple[str, dict[str, list[RunData]]]]:
    """What each figure draws: file name -> (title, {curve label: the runs of that curve}).

    Per env, ``curves_<env>.png`` (Figure 1's layout) and one ``sweep_<env>_<algo>_<key>.png`` per
    swept setting (Figure 2's). A sweep figure's curves are ordered by value, largest first; the
    algorithm's unswept variant joins it as the default value (read from its config.json) when the
    folder has it. Figure 1 draws every variant except those of a setting swept over two or more
    values, which would crowd it.
    """
    by_group: dict[tuple[str, str], list[RunData]] = defaultdict(list)
    for run in runs:
        by_group[(run.env_id, run.variant)].append(run)
    figures: dict[str, tuple[str, dict[str, list[RunData]]]] = {}
    bands = "mean ± std over seeds (cost bands clipped at 0)"
    for env_id in dict.fromkeys(r.env_id for r in runs):
        curves = {variant: members for (env, variant), members in by_group.items() if env == env_id}
        sweeps: dict[tuple[str, str], dict[str, list[RunData]]] = defaultdict(dict)
        for variant, members in curves.items():
            for key, value in _settings(variant).items():
                sweeps[(members[0].algo, key)][f"{key}={value}"] = members
        in_sweeps = {m[0].variant for swept in sweeps.values() if len(swept) > 1 for m in swept.values()}
        figure_one = {v: m for v, m in curves.items() if v not in in_sweeps}
        figures[f"curves_{env_id}.png"] = (f"{env_id}: {bands}", figure_one or curves)
        for (algo, key), swept in sorted(sweeps.items()):
            default = curves.get(algo)
            if default and key in default[0].config:
                value = default[0].config[key]
                if not any(_settings(m[0].variant)[key] == str(value) for m in swept.values()):
                    swept[f"{key}={value} (default)"] = default
            ordered = dict(sorted(swept.items(), key=lambda item: _sweep_order(item[0])))
            figures[f"sweep_{env_id}_{algo}_{key}.png"] = (f"{env_id}: {algo.upper()} over {key}, {bands}", ordered)
    return figures


FIGURE_PATTERNS = ("curves_*.png", "sweep_*.png", f"curves_*.{VECTOR_FORMAT}", f"sweep_*.{VECTOR_FORMAT}")
"""The report's own figure files: those it did not draw this time are removed (stale)."""


def plot_figures(folder: Path, runs: Sequence[RunData]) -> list[Path]:
    """Draw every figure of :func:`figure_curves` into ``folder`` (PNG and PDF); return their paths.

    Figures left by an earlier report whose curves are gone (all their runs now not counted) are
    removed, so that every figure in the folder shows what this report counted.
    """
    written: list[Path] = []
    for name, (title, curves) in figure_curves(runs).items():
        written += _save_figure(draw_figure(title, curves, sweep=name.startswith("sweep_")), folder / name)
    for pattern in FIGURE_PATTERNS:
        for stale in folder.glob(pattern):
            if stale not in written:
                stale.unlink(missing_ok=True)
    return written


# --- the report --------------------------------------------------------------------------------------


@dataclass
class BenchReport:
    """What :func:`build_report` read and wrote."""

    folder: Path
    runs: list[RunData]
    not_counted: list[NotCounted]
    summaries: list[GroupSummary]
    figures: list[Path]
    partial: bool = False
    """True when the caller accepts a report with runs not counted (``--partial``)."""
    window: int = WINDOW
    """Iterations averaged into a run's final return and costs."""
    min_return: Optional[float] = None
    """When set, the table counts the seeds ending feasible with at least this return."""

    @property
    def table(self) -> str:
        """The table, then the extended runs and the folders not counted."""
        notes = format_notes(self.runs, self.not_counted)
        return format_table(self.summaries, self.window, self.min_return) + ("\n\n" + notes if notes else "")

    @property
    def exit_code(self) -> int:
        """1 when some folder is not counted and the caller did not accept a partial report, else 0."""
        return 1 if self.not_counted and not self.partial else 0


def build_report(folder: str | os.PathLike, partial: bool = False, window: int = WINDOW,
                 min_return: Optional[float] = None) -> BenchReport:
    """Read a bench folder; write its summaries and figures; return what was counted and what not.

    Raises FileNotFoundError when ``folder`` is not a folder, NothingToReport (a FileNotFoundError)
    when no run in it is counted, and RunFolderError when a summary or figure cannot be written.
    """
    folder = Path(folder)
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise FileNotFoundError(f"{folder} {what}; expected a bench folder (made by safe-suite bench)")
    contents = load_bench(folder)
    if not contents.runs:
        if contents.not_counted:
            raise NothingToReport(f"{folder} holds no finished run to report: {len(contents.not_counted)} "
                                  f"folder(s) not counted (listed above)", contents.not_counted)
        raise NothingToReport(f"{folder} holds no run folders (expected <env>/<variant>/seed_<k>/, as safe-suite "
                              f"bench writes them)")
    summaries = summarize(contents.runs, window)
    write_summaries(folder, summaries, contents.not_counted, window)
    figures = plot_figures(folder, contents.runs)
    return BenchReport(folder, contents.runs, contents.not_counted, summaries, figures, partial, window, min_return)


def report_command(folder: str | os.PathLike, partial: bool = False, claims: bool = False,
                   name: str = "safe-suite report", window: int = WINDOW, min_return: Optional[float] = None) -> int:
    """``safe-suite report DIR [--partial] [--claims] [--window N] [--min-return R]``: print the report;
    return the exit status.

    0: every folder counted (or ``partial``); 1: some folder not counted (listed under the table),
    no run counted at all, or the summaries could not be written; 2: ``folder`` is not a folder.
    """
    try:
        report = build_report(folder, partial, window, min_return)
    except NothingToReport as error:
        if error.not_counted:
            print(format_notes([], error.not_counted))
        print(f"{name}: error: {error}", file=sys.stderr)
        return 1
    except FileNotFoundError as error:
        print(f"{name}: error: {error}", file=sys.stderr)
        return 2
    except RunFolderError as error:
        print(f"{name}: error: {error}", file=sys.stderr)
        return 1
    print(report.table)
    print()
    folder = Path(folder)
    print(f"summaries: {folder / SUMMARY_JSON}, {folder / SUMMARY_CSV}; figures: "
          f"{', '.join(str(f) for f in report.figures)}")
    if claims:
        from safe_suite.bench.claims import claims_for_runs

        print()
        print("the paper's claims (Section 5, Appendix A) on these runs:")
        print(claims_for_runs(report.runs))
    if report.exit_code:
        print(f"{name}: {len(report.not_counted)} folder(s) not counted (listed under the table); the report "
              f"covers the other {len(report.runs)} run(s); pass --partial to accept that", file=sys.stderr)
    return report.exit_code
