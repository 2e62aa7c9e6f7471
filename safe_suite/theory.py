"""``safe-suite theory``: CRPO-NPG against primal-dual NPG on random tabular CMDPs (Theorem 1's setting).

For every T in ``--iterations`` and each of ``--cmdps`` random CMDPs (:func:`algos.tabular.random_cmdp`,
seeds ``--seed``, ``--seed + 1``, ...), both methods run with exact Q and their default constants, and
the exact constrained optimum ``J*`` comes from the occupancy LP. Reported for the N_0 average (the mean
of the iterates' values over N_0, which is ``E[J(w_out)]`` for ``w_out ~ Uniform(N_0)``; all iterates
for primal-dual):

* relative optimality gap ``(J* - E[J_0(w_out)]) / |J*|`` (negative: more reward than J*, which the
  tolerance allows);
* constraint violation ``max_i (E[J_i(w_out)] - d_i)`` (negative: every constraint met with room).

The table gives their means over the CMDPs against T and the least-squares slope of log(error) on log(T),
the error being the mean over CMDPs of ``|gap|`` and of ``max(violation, 0)``. Theorem 1 says CRPO's
gap and violation are O(T^-1/2); the paper contrasts this with primal-dual's O(T^-1/4) violation.

``safe-suite theory`` (:mod:`safe_suite.cli.theory`) writes ``theory.png`` (and with ``--json``
``theory.json``) to ``--out``; this module holds the experiment.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from algos import tabular

METHODS = {"crpo": "CRPO-NPG", "primal-dual": "primal-dual NPG"}

#: The bounds CRPO-NPG is held to at the largest T (8 states, 3 actions, 2 constraints, gamma 0.9).
ACCEPT_RELATIVE_GAP = 0.02
ACCEPT_VIOLATION = 0.02
ACCEPT_SLOPE = -0.4


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One method on one CMDP at one T."""

    method: str
    """Key of :data:`METHODS`."""
    iterations: int
    """T."""
    cmdp_seed: int
    """Seed of :func:`algos.tabular.random_cmdp`."""
    optimal_reward: float
    """J* from the LP."""
    n0_reward: float
    """E[J_0(w_out)], the N_0 mean."""
    n0_costs: list[float]
    """E[J_i(w_out)] for each constraint."""
    limits: list[float]
    """d_i."""
    n0_fraction: float
    """|N_0| / T."""
    seconds: float
    """Wall time of the run."""

    @property
    def relative_gap(self) -> float:
        """(J* - E[J_0(w_out)]) / |J*|."""
        return (self.optimal_reward - self.n0_reward) / abs(self.optimal_reward)

    @property
    def violation(self) -> float:
        """max_i (E[J_i(w_out)] - d_i)."""
        return max(c - d for c, d in zip(self.n0_costs, self.limits))


def _run_one(method: str, cmdp: tabular.TabularCMDP, iterations: int, args: argparse.Namespace,
             seed: int) -> tabular.TabularRunResult:
    if method == "crpo":
        return tabular.crpo_npg(cmdp, iterations, step_scale=args.step_scale,
                                tolerance_scale=args.tolerance_scale, evaluation=args.evaluation,
                                td_iterations=args.td_iterations, seed=seed)
    return tabular.primal_dual_npg(cmdp, iterations, step_scale=args.step_scale,
                                   dual_step_scale=args.dual_step_scale, evaluation=args.evaluation,
                                   td_iterations=args.td_iterations, seed=seed)


def fitted_slope(iterations: list[int], errors: list[float]) -> float:
    """Least-squares slope of log(error) on log(T) over the points with error > 0 (NaN if fewer than 2)."""
    points = [(math.log(t), math.log(e)) for t, e in zip(iterations, errors) if e > 0 and math.isfinite(e)]
    if len(points) < 2:
        return math.nan
    x, y = np.array(points).T
    return float(np.polyfit(x, y, 1)[0])


def summarise(records: list[RunRecord], methods: list[str], iterations: list[int]) -> dict[str, dict]:
    """Per method: per-T means over the CMDPs, the errors the slopes are fitted to, and the slopes."""
    summary: dict[str, dict] = {}
    for method in methods:
        rows = []
        for t in iterations:
            group = [r for r in records if r.method == method and r.iterations == t]
            gaps = np.array([r.relative_gap for r in group])
            violations = np.array([r.violation for r in group])
            rows.append({
                "iterations": t,
                "mean_relative_gap": float(np.mean(gaps)),
                "mean_abs_relative_gap": float(np.mean(np.abs(gaps))),
                "worst_abs_relative_gap": float(np.max(np.abs(gaps))),
                "mean_violation": float(np.mean(violations)),
                "mean_positive_violation": float(np.mean(np.maximum(violations, 0.0))),
                "worst_violation": float(np.max(violations)),
                "mean_n0_fraction": float(np.mean([r.n0_fraction for r in group])),
            })
        summary[method] = {
            "rows": rows,
            "gap_slope": fitted_slope(iterations, [r["mean_abs_relative_gap"] for r in rows]),
            "violation_slope": fitted_slope(iterations, [r["mean_positive_violation"] for r in rows]),
        }
    return summary


def format_table(summary: dict[str, dict], num_cmdps: int) -> str:
    """The printed table: one block per method, one row per T, slopes underneath."""
    lines = [f"N_0-average of each method vs the LP optimum, mean over {num_cmdps} random CMDPs "
             "(gap = (J* - J_0)/|J*|, violation = max_i (J_i - d_i))"]
    header = f"{'method':<16} {'T':>6} {'gap':>9} {'|gap|':>8} {'worst|gap|':>10} {'violation':>10} " \
             f"{'worst viol':>10} {'|N_0|/T':>8}"
    lines += [header, "-" * len(header)]
    for method, block in summary.items():
        for row in block["rows"]:
            lines.append(
                f"{METHODS[method]:<16} {row['iterations']:>6d} {row['mean_relative_gap']:>+9.4f} "
                f"{row['mean_abs_relative_gap']:>8.4f} {row['worst_abs_relative_gap']:>10.4f} "
                f"{row['mean_violation']:>+10.4f} {row['worst_violation']:>+10.4f} {row['mean_n0_fraction']:>8.3f}"
            )
        lines.append(f"{METHODS[method]:<16} log-log slope vs T: |gap| {block['gap_slope']:+.2f}, "
                     f"violation+ {block['violation_slope']:+.2f}")
        lines.append("")
    return "\n".join(lines).rstrip()


def check_bounds(summary: dict[str, dict]) -> tuple[bool, str]:
    """CRPO at the largest T against the bounds above: every CMDP's gap and violation, and both slopes."""
    if "crpo" not in summary:
        return True, "CRPO bounds: not checked (CRPO not run)"
    block = summary["crpo"]
    last = block["rows"][-1]
    checks = [
        (last["worst_abs_relative_gap"] <= ACCEPT_RELATIVE_GAP,
         f"worst |gap| at T={last['iterations']}: {last['worst_abs_relative_gap']:.4f} <= {ACCEPT_RELATIVE_GAP}"),
        (last["worst_violation"] <= ACCEPT_VIOLATION,
         f"worst violation at T={last['iterations']}: {last['worst_violation']:+.4f} <= {ACCEPT_VIOLATION}"),
        (block["gap_slope"] <= ACCEPT_SLOPE, f"|gap| slope {block['gap_slope']:+.2f} <= {ACCEPT_SLOPE}"),
        (block["violation_slope"] <= ACCEPT_SLOPE,
         f"violation slope {block['violation_slope']:+.2f} <= {ACCEPT_SLOPE}"),
    ]
    passed = all(ok for ok, _ in checks)
    text = "CRPO against its bounds: " + ("PASS" if passed else "FAIL") + "\n" + "\n".join(
        f"  [{'ok' if ok else 'FAIL'}] {what}" for ok, what in checks)
    return passed, text


def plot(records: list[RunRecord], summary: dict[str, dict], iterations: list[int], path: Path) -> None:
    """Two log-log panels (|gap| and violation+ against T): mean over CMDPs, each CMDP faint, 1/sqrt(T) and
    T^-1/4 guides."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"crpo": "tab:blue", "primal-dual": "tab:orange"}
    figure, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    panels = (("mean_abs_relative_gap", "gap_slope", lambda r: abs(r.relative_gap),
               "|J* - E J_0(w_out)| / |J*|"),
              ("mean_positive_violation", "violation_slope", lambda r: max(r.violation, 0.0),
               "max_i (E J_i(w_out) - d_i)+"))
    t = np.array(iterations, dtype=float)
    for axis, (key, slope_key, per_run, label) in zip(axes, panels):
        anchor = None
        for method, block in summary.items():
            for seed in sorted({r.cmdp_seed for r in records}):
                runs = sorted((r for r in records if r.method == method and r.cmdp_seed == seed),
                              key=lambda r: r.iterations)
                ys = [per_run(r) for r in runs]
                axis.plot([r.iterations for r in runs], [y if y > 0 else np.nan for y in ys],
                          color=colours[method], alpha=0.15, linewidth=0.8)
            means = np.array([row[key] for row in block["rows"]])
            axis.plot(t, np.where(means > 0, means, np.nan), "o-", color=colours[method],
                      label=f"{METHODS[method]} (slope {block[slope_key]:+.2f})")
            if anchor is None and np.all(means > 0):
                anchor = means[0]
        if anchor is not None:
            axis.plot(t, anchor * (t / t[0]) ** -0.5, "k--", linewidth=0.8, label="~ T^-1/2")
            axis.plot(t, anchor * (t / t[0]) ** -0.25, "k:", linewidth=0.8, label="~ T^-1/4")
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("iterations T")
        axis.set_ylabel(label)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    axes[0].set_title("optimality gap of the N_0 average")
    axes[1].set_title("constraint violation of the N_0 average")
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def run_sweep(args: argparse.Namespace, progress: Callable[[str], None]) -> list[RunRecord]:
    """Every method of ``args.methods`` on ``args.cmdps`` random CMDPs at every T of ``args.iterations``.

    ``args`` holds ``safe-suite theory``'s settings (:mod:`safe_suite.cli.theory`); ``progress`` gets
    one line per CMDP batch and per (T, method).
    """
    cmdp_seeds = [args.seed + k for k in range(args.cmdps)]
    cmdps, optima = [], []
    for seed in cmdp_seeds:
        cmdp = tabular.random_cmdp(args.states, args.actions, args.constraints, args.gamma, seed=seed)
        cmdps.append(cmdp)
        optima.append(cmdp.solve_lp()[0])
    progress(f"{len(cmdps)} random CMDPs ({args.states} states, {args.actions} actions, "
             f"{args.constraints} constraints, gamma {args.gamma}) and their LP optima ready")

    total_work = len(args.methods) * len(cmdps) * sum(args.iterations)
    done_work = 0
    records: list[RunRecord] = []
    for t in args.iterations:
        for method in args.methods:
            for seed, cmdp, optimum in zip(cmdp_seeds, cmdps, optima):
                run_started = time.perf_counter()
                result = _run_one(method, cmdp, t, args, seed)
                reward, costs = result.n0_mean_values()
                records.append(RunRecord(
                    method=method, iterations=t, cmdp_seed=seed, optimal_reward=optimum,
                    n0_reward=reward, n0_costs=[float(c) for c in costs], limits=cmdp.limits.tolist(),
                    n0_fraction=float(result.in_n0.mean()), seconds=time.perf_counter() - run_started,
                ))
                done_work += t
            group = [r for r in records if r.method == method and r.iterations == t]
            progress(f"{METHODS[method]:<16} T={t:<6d} mean gap {np.mean([r.relative_gap for r in group]):+.4f} "
                     f"mean violation {np.mean([r.violation for r in group]):+.4f}  "
                     f"({done_work / total_work:.0%} of the work)")
    return records
