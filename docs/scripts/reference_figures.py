"""The figures of docs/reference.md: return and cost against env steps of every committed reference run,
mean ± std over its seeds (10-iteration rolling means), OmniSafe's published 1e7 values marked at 10M.

    python docs/scripts/reference_figures.py            # writes docs/reference/curves_<task>.png
    python docs/scripts/reference_figures.py docs/reference_2m --window 100   # the 2M-step row's folder

Reads ``FOLDER/<task>/<algo>/seed_<k>/metrics.csv``, ``docs/omnisafe_velocity_1e7.csv`` and
``docs/omnisafe_navigation_1e7.csv``. Our
algorithm names map to OmniSafe's rows as the page's tables do (pdo with Adam is TRPOLag). OmniSafe's
marks sit at the right end of the axis (10M for the 10M runs, the runs' end otherwise).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DOCS = Path(__file__).resolve().parents[1]
REFERENCE = DOCS / "reference"
OMNISAFE = {"cpo": "CPO", "ppo-lag": "PPOLag", "trpo-pid": "TRPOPID", "pdo-dual_optimizer=adam": "TRPOLag",
            "trpo": "TRPO"}


BEST = "best constrained"
# OmniSafe's best constrained 1e7 returns, the CRPO targets docs/reference.md uses (CUP on Hopper, FOCOPS on
# HalfCheetah: rows of the same README table that omnisafe_velocity_1e7.csv does not copy; TRPOPID on PointGoal1,
# TRPOEarlyTerminated on CarGoal1: the highest return of omnisafe_navigation_1e7.csv at a cost <= 25); costs not marked.
BEST_CONSTRAINED = {"SafeHopperVelocity-v0": 1716.0, "SafeHalfCheetahVelocity-v0": 2965.0, "SafePointGoal1-v0": 19.24,
                    "SafeCarGoal1-v0": 22.09}
TABLES = ("omnisafe_velocity_1e7.csv", "omnisafe_navigation_1e7.csv")


def published() -> dict[tuple[str, str], tuple[float, float]]:
    """(task, OmniSafe algorithm) -> (return, cost) of its Table 2 at 1e7, and (task, BEST) -> (its best
    constrained return, NaN)."""
    marks = {}
    for table in TABLES:
        lines = [line for line in (DOCS / table).read_text().splitlines() if not line.startswith("#")]
        marks.update({(row["env_id"], row["algorithm"]): (float(row["return_mean"]), float(row["cost_mean"]))
                      for row in csv.DictReader(lines)})
    marks.update({(task, BEST): (value, float("nan")) for task, value in BEST_CONSTRAINED.items()})
    return marks


def runs(task: Path) -> dict[str, list[dict[str, np.ndarray]]]:
    """algorithm folder -> one dict of columns per seed."""
    found: dict[str, list[dict[str, np.ndarray]]] = {}
    for metrics in sorted(task.glob("*/seed_*/metrics.csv")):
        with metrics.open() as handle:
            rows = list(csv.DictReader(handle))
        cost = next(key for key in rows[0] if key.startswith("cost_"))
        found.setdefault(metrics.parent.parent.name, []).append(
            {"steps": np.array([float(r["env_steps"]) for r in rows]), "return": np.array([float(r["return"]) for r in rows]),
             "cost": np.array([float(r[cost]) for r in rows])})
    return found


def rolling(values: np.ndarray, window: int) -> np.ndarray:
    return np.convolve(values, np.ones(window) / window, mode="valid")


def figure(task: Path, marks: dict[tuple[str, str], tuple[float, float]], window: int) -> Path:
    fig, (ax_return, ax_cost) = plt.subplots(1, 2, figsize=(12, 5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    found = sorted(runs(task).items())
    end = max(seed["steps"][-1] for _, seeds in found for seed in seeds) / 1e6
    for colour, (algo, seeds) in zip(colours * 3, found):
        length = min(len(seed["steps"]) for seed in seeds)
        steps = seeds[0]["steps"][:length][window - 1:] / 1e6
        for ax, key in ((ax_return, "return"), (ax_cost, "cost")):
            curves = np.stack([rolling(seed[key][:length], window) for seed in seeds])
            mean, std = curves.mean(axis=0), curves.std(axis=0)
            ax.plot(steps, mean, color=colour, label=f"{algo} ({len(seeds)} seed{'s' * (len(seeds) > 1)})")
            ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2, linewidth=0)
        # a variant's algorithm from its config.json (pdo-dual_optimizer=adam is OmniSafe's TRPOLag, kept whole)
        base = algo if algo in OMNISAFE else json.loads(next((task / algo).glob("seed_*/config.json")).read_text())["algo"]
        # CRPO and PDO have no OmniSafe row: their mark is its best constrained one (the CRPO target)
        mark = marks.get((task.name, BEST if base in ("crpo", "pdo") else OMNISAFE.get(base, "")))
        if mark is not None:  # OmniSafe's published value at 1e7 steps, in the algorithm's colour (its best: black)
            tint = "black" if base in ("crpo", "pdo") else colour
            ax_return.plot([end * 1.015], [mark[0]], marker="<", color=tint, markersize=9, clip_on=False)
            ax_cost.plot([end * 1.015], [mark[1]], marker="<", color=tint, markersize=9, clip_on=False)
    ax_cost.axhline(25, color="black", linestyle="--", linewidth=1, label="limit 25")
    if ax_cost.get_ylim()[1] > 100:
        ax_cost.set_yscale("symlog", linthresh=50, linscale=2)
    ax_cost.set_ylim(bottom=0)
    for ax, name in ((ax_return, "return"), (ax_cost, "cost" + " (symlog above 50)" * (ax_cost.get_yscale() == "symlog"))):
        ax.set_xlabel("env steps (millions)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    handles, labels = ax_return.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"{task.name}: training episodes, {window}-iteration means (± std over seeds); "
                 "◀ OmniSafe at 1e7 (black: its best constrained)")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    out = task.parent / f"curves_{task.name}.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the reference runs' figures, one per task folder")
    parser.add_argument("folder", nargs="?", type=Path, default=REFERENCE, help="default docs/reference")
    parser.add_argument("--window", type=int, default=10, help="iterations per rolling mean (default 10)")
    args = parser.parse_args(argv)
    marks = published()
    for task in sorted(path for path in args.folder.iterdir() if path.is_dir()):
        print(figure(task, marks, args.window))
    return 0


if __name__ == "__main__":
    sys.exit(main())
