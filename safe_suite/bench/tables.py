"""A bench's summaries as text and files: the terminal table and its notes, ``summary.json`` and ``summary.csv``.

This module owns the report's file formats (the figures are :mod:`safe_suite.bench.figures`'), written
atomically through ``algos.run_folder``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Optional, Sequence

from algos.run_folder import atomic_write_text
from safe_suite.bench.data import NotCounted, RunData
from safe_suite.bench.summaries import WINDOW, GroupSummary, Statistic, averaged_iterations

SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"


def _format_steps(statistic: Statistic, count: int, seeds: int) -> str:
    """``steps (k/n)`` of the seeds that reached and kept feasibility, ``never (0/n)`` when none did."""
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


def _window_text(summaries: Sequence[GroupSummary], window: int) -> str:
    """What the final numbers average: ``the last 10 iterations``, or as many as shorter runs have."""
    fewest, most = averaged_iterations(summaries, window)
    if fewest == most == window:
        return f"the last {window} iterations"
    if fewest == most:
        return f"the last {fewest} iterations (all the runs have; the window is {window})"
    return f"the last {fewest}-{most} iterations (the window of {window}, or all a shorter run has)"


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
        lines = [f"{env_id}: mean ± std over seeds of {_window_text(rows, window)}"]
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

