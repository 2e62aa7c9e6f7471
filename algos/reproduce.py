"""Re-run the first iterations of a stored run from its ``config.json`` and compare its metrics rows.

A run's numbers depend only on its config (``algos.train``: everything random in iteration t is
seeded from (seed, t)), so the first k rows of ``metrics.csv`` of any run, reference runs included,
can be checked on another machine or checkout:

    python -m algos.reproduce docs/reference/SafeHopperVelocity-v0/cpo/seed_0 --iterations 5

Every column is compared as written (the text of the CSV, so bit for bit), except ``wall_time``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from algos.run_folder import CONFIG, METRICS, read_config

IGNORED_COLUMNS = ("wall_time",)
FINGERPRINT_FILE = "arithmetic.json"
"""Beside a folder of stored runs: the :func:`arithmetic_fingerprint` of the machine that trained them."""


def arithmetic_fingerprint() -> str:
    """sha256 of a few float32 torch results the trainers depend on (matrix products of the batch sizes a
    run uses, tanh, a backward pass, one Adam step), on one thread.

    Two machines whose CPUs take different kernel paths (vector widths, fused multiply-adds) round these
    differently, and then a run's numbers differ from the first iteration on: bit-for-bit reproduction
    holds between machines with the same fingerprint (measured: this suite's runs on two 2-core VMs of
    the same kind differed from each other)."""
    import hashlib

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        generator = torch.Generator().manual_seed(0)
        digest = hashlib.sha256()
        layer = torch.nn.Linear(11, 64)
        with torch.no_grad():
            for parameter in layer.parameters():
                parameter.copy_(torch.randn(parameter.shape, generator=generator))
        optimizer = torch.optim.Adam(layer.parameters(), lr=1e-3)
        for rows in (1, 7, 64, 128, 200, 4000, 20000):
            inputs = torch.randn(rows, 11, generator=generator)
            output = torch.tanh(layer(inputs))
            loss = output.pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            digest.update(output.detach().numpy().tobytes())
            digest.update(layer.weight.detach().numpy().tobytes())
        return digest.hexdigest()
    finally:
        torch.set_num_threads(threads)


def same_arithmetic(folder: str | Path) -> Optional[str]:
    """None when this machine's :func:`arithmetic_fingerprint` is the one stored in ``folder``'s
    ``arithmetic.json``; else the reason bit-for-bit reproduction cannot be expected here."""
    import json

    path = Path(folder) / FINGERPRINT_FILE
    if not path.is_file():
        return None
    stored = json.loads(path.read_text())["sha256"]
    if stored == arithmetic_fingerprint():
        return None
    return (f"the runs in {folder} were trained on a machine whose float32 arithmetic differs from this one's "
            f"({FINGERPRINT_FILE}): their numbers reproduce bit for bit only on such a machine")


def read_metrics_rows(path: Path) -> list[dict[str, str]]:
    """metrics.csv's rows as text, without the columns that vary from run to run (wall time)."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        for column in IGNORED_COLUMNS:
            row.pop(column, None)
    return rows


def compare_rows(stored: Sequence[dict[str, str]], fresh: Sequence[dict[str, str]]) -> list[str]:
    """One line per difference between two runs' rows (an empty list: identical)."""
    differences = []
    if len(fresh) < len(stored):
        differences.append(f"{len(stored)} rows stored, {len(fresh)} re-run")
    for number, (old, new) in enumerate(zip(stored, fresh), start=1):
        if list(old) != list(new):
            differences.append(f"iteration {number}: columns {list(old)} stored, {list(new)} re-run")
            continue
        changed = [f"{key} {old[key]} != {new[key]}" for key in old if old[key] != new[key]]
        if changed:
            differences.append(f"iteration {number}: " + "; ".join(changed))
    return differences


def reproduce(run_dir: str | Path, iterations: Optional[int] = None, work_dir: Optional[str | Path] = None,
              progress: bool = False) -> list[str]:
    """Train the first ``iterations`` (default: all) of the run in ``run_dir`` afresh and compare.

    The fresh run goes to ``work_dir`` (default: a temporary folder, removed afterwards). Returns
    the differences, one line each; an empty list means the rows are identical apart from wall time.
    """
    from algos.train import train

    run_dir = Path(run_dir)
    if not (run_dir / CONFIG).is_file() or not (run_dir / METRICS).is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder: it needs {CONFIG} and {METRICS}")
    config = read_config(run_dir)
    stored = read_metrics_rows(run_dir / METRICS)
    count = len(stored) if iterations is None else min(iterations, len(stored))
    if count < 1:
        raise ValueError(f"{run_dir}: nothing to compare ({len(stored)} rows stored, {iterations} asked)")
    config = dataclasses.replace(config, iterations=count)
    with tempfile.TemporaryDirectory(dir=work_dir) as scratch:
        train(config, Path(scratch) / "run", progress=progress)
        fresh = read_metrics_rows(Path(scratch) / "run" / METRICS)
    return compare_rows(stored[:count], fresh)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m algos.reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders (config.json and metrics.csv)")
    parser.add_argument("--iterations", type=int, default=5, help="rows to re-run and compare (default %(default)s)")
    args = parser.parse_args(argv)
    failed = 0
    for run in args.runs:
        differences = reproduce(run, args.iterations)
        print(f"{run}: {'identical' if not differences else 'DIFFERS'} over {args.iterations} iterations")
        for line in differences:
            print(f"  {line}")
        failed += bool(differences)
    print(f"{len(args.runs) - failed} reproduced, {failed} differ")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
