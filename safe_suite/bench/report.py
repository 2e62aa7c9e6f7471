"""Turn a bench folder into tables, ``summary.json`` / ``summary.csv`` and figures, from the folder alone.

Every number comes from the run folders (``<env>/<variant>/seed_<k>/config.json`` and
``metrics.csv``), so ``safe-suite report DIR`` rebuilds exactly what ``safe-suite bench`` printed.

Definitions (``window`` = 10 iterations by default):

* a run's *final* return / cost = the mean over its last ``window`` iterations;
* a run is *feasible* when every final cost is <= its limit d_i;
* a run *reached and kept* feasibility at iteration k when, from k to its end, the rolling mean of
  every cost over the trailing ``window`` iterations stays <= its limit; the table reports the env
  steps at k (mean over the seeds that got there, with how many did).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import statistics
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

WINDOW = 10
SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"


@dataclass
class RunData:
    """One run folder, read back."""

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

    @property
    def algo(self) -> str:
        return self.variant.split("-", 1)[0]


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
    """One (env, variant) over its seeds."""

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
    per_seed: list[dict[str, Any]] = field(default_factory=list)


def _read_run(path: Path) -> RunData | None:
    config_path, metrics_path = path / "config.json", path / "metrics.csv"
    if not config_path.is_file() or not metrics_path.is_file():
        return None
    config = json.loads(config_path.read_text())
    with open(metrics_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return None
    cost_names = tuple(column[len("cost_"):] for column in rows[0] if column.startswith("cost_"))
    limits = tuple(float(d) for d in (config.get("cost_limits") or [float("nan")] * len(cost_names)))
    return RunData(
        env_id=path.parent.parent.name,
        variant=path.parent.name,
        seed=int(path.name.removeprefix("seed_")),
        path=path,
        cost_names=cost_names,
        cost_limits=limits,
        env_steps=np.array([float(r["env_steps"]) for r in rows]),
        returns=np.array([float(r["return"]) for r in rows]),
        costs=np.array([[float(r[f"cost_{name}"]) for name in cost_names] for r in rows]).reshape(len(rows), -1),
        wall_time=float(rows[-1]["wall_time"]),
        config=config,
    )


def load_bench(folder: str | os.PathLike) -> list[RunData]:
    """Every run folder under ``folder`` (``<env>/<variant>/seed_<k>/``) that has metrics."""
    runs = []
    for path in sorted(Path(folder).glob("*/*/seed_*")):
        if path.is_dir():
            run = _read_run(path)
            if run is not None:
                runs.append(run)
    return sorted(runs, key=lambda r: (r.env_id, r.variant, r.seed))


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
    """One summary per (env, variant), in env then variant order."""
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
                "final_return": float(run.returns[-window:].mean()),
                "final_costs": {n: float(c) for n, c in zip(names, final_costs)},
                "feasible": bool(np.all(final_costs <= np.asarray(limits) + 1e-12)),
                "steps_to_feasible": steps_to_kept_feasibility(run, window),
                "wall_time": run.wall_time,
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
            per_seed=per_seed,
        ))
    return summaries


def _format_steps(statistic: Statistic, count: int, seeds: int) -> str:
    if count == 0:
        return f"never (0/{seeds})"
    return f"{statistic.mean:,.0f} ({count}/{seeds})"


def format_table(summaries: Sequence[GroupSummary], window: int = WINDOW) -> str:
    """The terminal table: one block per env, one row per variant."""
    blocks = []
    for env_id in dict.fromkeys(s.env_id for s in summaries):
        rows = [s for s in summaries if s.env_id == env_id]
        names = list(rows[0].final_costs)
        header = ["variant", "seeds", "iters", "return"]
        header += [f"{n} (d={rows[0].cost_limits[n]:g})" for n in names]
        header += ["feasible", "steps to feasible (kept)", "wall s/run"]
        table = [header]
        for s in rows:
            table.append([
                s.variant, str(s.seeds), str(s.iterations), s.final_return.format(),
                *[s.final_costs[n].format() for n in names],
                f"{s.feasible_fraction:.0%}",
                _format_steps(s.steps_to_feasible, s.seeds_kept_feasible, s.seeds),
                f"{s.wall_time.mean:,.0f}",
            ])
        widths = [max(len(row[i]) for row in table) for i in range(len(header))]
        lines = [f"{env_id}: mean ± std over seeds of the last {window} iterations"]
        for k, row in enumerate(table):
            lines.append("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths))))
            if k == 0:
                lines.append("  ".join("-" * w for w in widths))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_summaries(folder: Path, summaries: Sequence[GroupSummary]) -> tuple[Path, Path]:
    """``summary.json`` (everything, per seed too) and ``summary.csv`` (one row per env and variant)."""
    def clean(value: Any) -> Any:
        if isinstance(value, float) and math.isnan(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, list):
            return [clean(v) for v in value]
        return value

    json_path, csv_path = folder / SUMMARY_JSON, folder / SUMMARY_CSV
    _atomic_write_text(json_path, json.dumps({"window": WINDOW, "groups": [clean(asdict(s)) for s in summaries]}, indent=2))
    all_names = list(dict.fromkeys(n for s in summaries for n in s.final_costs))
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(
        ["env", "variant", "seeds", "iterations", "env_steps", "return_mean", "return_std"]
        + [f"cost_{n}_{k}" for n in all_names for k in ("mean", "std", "limit")]
        + ["feasible_fraction", "seeds_kept_feasible", "steps_to_feasible_mean", "wall_time_mean"]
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
               "" if math.isnan(s.steps_to_feasible.mean) else s.steps_to_feasible.mean, s.wall_time.mean]
        )
    _atomic_write_text(csv_path, buffer.getvalue())
    return json_path, csv_path


# --- figures --------------------------------------------------------------------------------------


def _mean_curves(members: Sequence[RunData]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, std) over seeds of [return, cost_1..p], on the common iterations."""
    length = min(len(r.returns) for r in members)
    stacked = np.stack([np.column_stack([r.returns[:length], r.costs[:length]]) for r in members])
    return members[0].env_steps[:length], stacked.mean(axis=0), stacked.std(axis=0)


def _plot_panels(path: Path, title: str, curves: dict[str, list[RunData]]) -> Path:
    """One figure: return and each cost against env steps, a mean ± std band per curve, limits dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    first = next(iter(curves.values()))[0]
    panels = ["return", *first.cost_names]
    figure, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.2), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (label, members) in enumerate(curves.items()):
        steps, mean, std = _mean_curves(members)
        for p, axis in enumerate(axes[0]):
            color = colors[k % len(colors)]
            axis.plot(steps, mean[:, p], color=color, lw=1.5, label=f"{label} ({len(members)} seeds)")
            axis.fill_between(steps, mean[:, p] - std[:, p], mean[:, p] + std[:, p], color=color, alpha=0.2, lw=0)
    thousands = matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1e3:g}k" if x else "0")
    for p, axis in enumerate(axes[0]):
        if p > 0:
            axis.axhline(first.cost_limits[p - 1], color="black", ls="--", lw=1, label="limit")
        axis.set_title(panels[p] if p == 0 else f"cost: {panels[p]}")
        axis.set_xlabel("env steps")
        axis.xaxis.set_major_formatter(thousands)
        axis.grid(alpha=0.3)
    # One legend for every panel, below them: the curves, then the limit line.
    handles, labels = axes[0][-1].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=8, frameon=False)
    figure.suptitle(title, fontsize=10)
    rows = math.ceil(len(labels) / 5)
    figure.tight_layout(rect=(0, 0.07 * rows + 0.02, 1, 1))
    tmp = path.with_name(path.name + ".tmp.png")
    figure.savefig(tmp, dpi=80)
    plt.close(figure)
    os.replace(tmp, path)
    return path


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
    for env_id in dict.fromkeys(r.env_id for r in runs):
        curves = {variant: members for (env, variant), members in by_group.items() if env == env_id}
        sweeps: dict[tuple[str, str], dict[str, list[RunData]]] = defaultdict(dict)
        for variant, members in curves.items():
            for key, value in _settings(variant).items():
                sweeps[(members[0].algo, key)][f"{key}={value}"] = members
        in_sweeps = {m[0].variant for swept in sweeps.values() if len(swept) > 1 for m in swept.values()}
        figure_one = {v: m for v, m in curves.items() if v not in in_sweeps}
        figures[f"curves_{env_id}.png"] = (f"{env_id}: mean ± std over seeds", figure_one or curves)
        for (algo, key), swept in sorted(sweeps.items()):
            default = curves.get(algo)
            if default and key in default[0].config:
                value = default[0].config[key]
                if not any(_settings(m[0].variant)[key] == str(value) for m in swept.values()):
                    swept[f"{key}={value} (default)"] = default
            ordered = dict(sorted(swept.items(), key=lambda item: _sweep_order(item[0])))
            figures[f"sweep_{env_id}_{algo}_{key}.png"] = (f"{env_id}: {algo.upper()} over {key}", ordered)
    return figures


def plot_figures(folder: Path, runs: Sequence[RunData]) -> list[Path]:
    """Draw every figure of :func:`figure_curves` into ``folder``; return their paths."""
    return [_plot_panels(folder / name, title, curves) for name, (title, curves) in figure_curves(runs).items()]


def build_report(folder: str | os.PathLike) -> tuple[str, list[GroupSummary], list[Path]]:
    """Read a bench folder; write its summaries and figures; return (table, summaries, figures)."""
    folder = Path(folder)
    runs = load_bench(folder)
    if not runs:
        raise FileNotFoundError(
            f"{folder} holds no run folders (<env>/<variant>/seed_<k>/ with config.json and metrics.csv)"
        )
    summaries = summarize(runs)
    write_summaries(folder, summaries)
    figures = plot_figures(folder, runs)
    return format_table(summaries), summaries, figures
