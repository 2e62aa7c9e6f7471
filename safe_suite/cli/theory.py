"""``safe-suite theory``: the options, the printed table and the written files around :mod:`safe_suite.theory`.

CRPO-NPG against primal-dual NPG on random tabular CMDPs (Theorem 1's setting); the experiment and
what it reports are described in :mod:`safe_suite.theory`. Writes ``theory.png`` (and with
``--json`` ``theory.json``) to ``--out``. Bad options exit 2 with argparse's usage and one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

HELP = "CRPO-NPG vs primal-dual NPG on tabular CMDPs"


def _positive_int_list(text: str) -> list[int]:
    """argparse type: comma-separated positive integers, sorted, each once."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return sorted(set(values))


def _method_list(text: str) -> list[str]:
    """argparse type: a comma-separated subset of the methods (crpo, primal-dual)."""
    from safe_suite.theory import METHODS

    methods = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        raise argparse.ArgumentTypeError(f"methods must be a comma-separated subset of {','.join(METHODS)}; got {text!r}")
    return methods


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``theory`` subcommand's options to ``parser``."""
    from algos import tabular
    from safe_suite.theory import ACCEPT_RELATIVE_GAP, ACCEPT_SLOPE, ACCEPT_VIOLATION, METHODS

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
    """Exit 2 (argparse's usage and one line) for a setting out of its range."""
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


def run(args: argparse.Namespace) -> int:
    """Run the sweep, print the table, write the figure (and JSON); 0 on success (1 if --check fails)."""
    from safe_suite.theory import check_bounds, format_table, plot, run_sweep, summarise

    _validate(args)
    started = time.perf_counter()

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"[theory {time.perf_counter() - started:6.1f}s] {message}", file=sys.stderr, flush=True)

    records = run_sweep(args, progress)
    summary = summarise(records, args.methods, args.iterations)
    passed, verdict = check_bounds(summary)
    print(format_table(summary, args.cmdps))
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
