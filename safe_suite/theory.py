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

Writes ``theory.png`` (and with ``--json`` ``theory.json``) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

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


def _positive_int_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return sorted(set(values))


def _method_list(text: str) -> list[str]:
    methods = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        raise argparse.ArgumentTypeError(f"methods must be a comma-separated subset of {','.join(METHODS)}; got {text!r}")
    return methods


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``theory`` subcommand's options to ``parser``."""
    parser.add_argument("--iterations", type=_positive_int_list, default=[100, 300, 1000, 3000, 10000],
                        metavar="T1,T2,...", help="values of T (default: 100,300,1000,3000,10000)")
    parser.add_argument("--cmdps", type=int, default=10, metavar="N", help="random CMDPs per T (default: 10)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the first random CMDP; the others use seed+1, seed+2, ... (default: 0)")
    parser.add_argument("--states", type=int, default=8, help="states per CMDP (default: 8)")
    parser.add_argument("--actions", type=int, default=3, help="actions per state (default: 3)")
    parser.add_argument("--constraints", type=int, default=2, help="cost constraints (default: 2)")
    parser.add_argument("--gamma", type=float, default=0.9, help="discount factor (default: 0.9)")
    parser.add_argument("--methods", type=_method_list, default=list(METHODS), metavar="M1,M2",
                        help="subset of crpo,primal-dual (default: both)")
    parser.add_argument("--step-scale", type=float, default=tabular.DEFAULT_STEP_SCALE,
                        help="alpha = scale (1-gamma)^1.5 / sqrt(|S||A|T), both methods "
                             f"(default: {tabular.DEFAULT_STEP_SCALE:g})")
    parser.add_argument("--tolerance-scale", type=float, default=tabular.DEFAULT_TOLERANCE_SCALE,
                        help="CRPO's eta = scale sqrt(|S||A|) / ((1-gamma)^1.5 sqrt(T)) "
                             f"(default: {tabular.DEFAULT_TOLERANCE_SCALE:g})")
    parser.add_argument("--dual-step-scale", type=float, default=tabular.DEFAULT_DUAL_STEP_SCALE,
                        help="primal-dual's beta = scale (1-gamma) / sqrt(T) "
                             f"(default: {tabular.DEFAULT_DUAL_STEP_SCALE:g})")
    parser.add_argument("--evaluation", choices=("exact", "td"), default="exact",
                        help="line 3 of Algorithm 1: exact Q, or TD(0) of eq. 3 (slow: a Python loop) "
                             "(default: exact)")
    parser.add_argument("--td-iterations", type=int, default=1000, metavar="K_IN",
                        help="TD(0) steps per iteration with --evaluation td (default: 1000)")
    parser.add_argument("--out", type=Path, default=Path("runs/theory"),
                        help="folder for theory.png (and theory.json) (default: runs/theory)")
    parser.add_argument("--json", action="store_true", help="also write the numbers to OUT/theory.json")
    parser.add_argument("--check", action="store_true",
                        help="exit 1 unless CRPO meets these bounds at the largest T "
                             f"(relative gap <= {ACCEPT_RELATIVE_GAP}, violation <= {ACCEPT_VIOLATION}, "
                             f"slopes <= {ACCEPT_SLOPE})")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.set_defaults(_theory_parser=parser)


def _validate(args: argparse.Namespace) -> None:
    def fail(message: str) -> None:
        parser = getattr(args, "_theory_parser", None)
        if parser is not None:
            parser.error(message)  # prints usage and the one-line message, exits 2
        raise SystemExit(f"safe-suite theory: error: {message}")

    if args.cmdps < 1:
        fail(f"--cmdps must be >= 1, got {args.cmdps}")
    if min(args.states, args.actions) < 1 or args.constraints < 1:
        fail("--states and --actions must be >= 1 and --constraints >= 1")
    if not 0.0 < args.gamma < 1.0:
        fail(f"--gamma must be strictly between 0 and 1, got {args.gamma}")
    for name in ("step_scale", "tolerance_scale", "dual_step_scale"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            fail(f"--{name.replace('_', '-')} must be a positive number, got {value}")
    if args.td_iterations < 1:
        fail(f"--td-iterations must be >= 1, got {args.td_iterations}")
    if args.out.exists() and not args.out.is_dir():
        fail(f"--out {args.out} exists and is not a folder")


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


def run(args: argparse.Namespace) -> int:
    """Run the sweep, print the table, write the figure (and JSON); 0 on success (1 if --check fails)."""
    _validate(args)
    started = time.perf_counter()

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"[theory {time.perf_counter() - started:6.1f}s] {message}", file=sys.stderr, flush=True)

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

    summary = summarise(records, args.methods, args.iterations)
    passed, verdict = check_bounds(summary)
    print(format_table(summary, len(cmdps)))
    print()
    print(verdict)

    args.out.mkdir(parents=True, exist_ok=True)
    figure_path = args.out / "theory.png"
    plot(records, summary, args.iterations, figure_path)
    print(f"figure: {figure_path}")
    if args.json:
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                    if not k.startswith("_") and isinstance(v, (str, int, float, bool, list, Path, type(None)))}
        payload = {
            "settings": settings,
            "summary": summary,
            "bounds_hold": passed,  # check_bounds: CRPO within its bounds (the printed PASS / FAIL)
            "runs": [dict(dataclasses.asdict(r), relative_gap=r.relative_gap, violation=r.violation)
                     for r in records],
            "seconds": time.perf_counter() - started,
        }
        json_path = args.out / "theory.json"
        json_path.write_text(json.dumps(payload, indent=2, allow_nan=True))
        print(f"numbers: {json_path}")
    progress(f"done in {time.perf_counter() - started:.1f}s")
    return 1 if (args.check and not passed) else 0
