"""Statistics of a bench folder's counted runs: one summary per (env, variant) over its seeds.

Definitions (``window`` = 10 iterations by default):

* a run's *final* return / cost = the mean over its last ``window`` iterations (all of them for a
  run of fewer iterations);
* a run is *feasible* when every final cost is <= its limit d_i;
* a run *reached and kept* feasibility at iteration k when, from k to its end, the rolling mean of
  every cost over the trailing ``window`` iterations stays <= its limit; the table reports the env
  steps at k (mean over the seeds that got there, with how many did).
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from safe_suite.bench.data import RunData

WINDOW = 10
"""Iterations averaged into a run's final return and costs, by default."""


@dataclass
class Statistic:
    """Mean and standard deviation over seeds (population std; 0 for one seed)."""

    mean: float
    std: float

    @classmethod
    def of(cls, values: Sequence[float]) -> "Statistic":
        """The statistic of ``values``, NaNs left out (NaN and NaN when nothing is left)."""
        values = [v for v in values if not math.isnan(v)]
        if not values:
            return cls(float("nan"), float("nan"))
        return cls(statistics.fmean(values), statistics.pstdev(values) if len(values) > 1 else 0.0)

    def format(self, digits: int = 1) -> str:
        """``mean ± std`` with ``digits`` decimals, ``n/a`` for no value."""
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



def averaged_iterations(summaries: Sequence[GroupSummary], window: int = WINDOW) -> tuple[int, int]:
    """The fewest and the most iterations averaged into a run's final numbers over ``summaries``' seeds:
    ``window``, or every iteration of a run that has fewer."""
    counts = [min(window, seed["iterations"]) for summary in summaries for seed in summary.per_seed]
    return (min(counts), max(counts)) if counts else (window, window)
