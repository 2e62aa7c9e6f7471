"""``safe-suite report``: rebuild a bench folder's table, summaries and figures from the folder alone.

Exit status as :func:`safe_suite.bench.report.report_command`: 0 when every folder is counted (or
``--partial``), 1 when some is not or nothing could be counted, 2 for a folder that is not one.
"""

from __future__ import annotations

import argparse

from safe_suite.cli._common import positive_int

HELP = "rebuild a bench folder's table, summaries and figures from the folder alone"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``report``'s arguments to ``parser``."""
    from safe_suite.bench.summaries import WINDOW

    parser.add_argument("folder", metavar="DIR", help="a bench folder (made by safe-suite bench)")
    parser.add_argument("--claims", action="store_true",
                        help="also check the paper's claims (a)-(e) on the folder's crpo / pdo variants and sweeps")
    parser.add_argument("--partial", action="store_true",
                        help="exit 0 even when some run folders are not counted (they are listed under the table)")
    parser.add_argument("--window", type=positive_int, default=WINDOW, metavar="N",
                        help=f"iterations averaged into a run's final return and costs (default {WINDOW}; "
                             "all of a shorter run's)")
    parser.add_argument("--min-return", type=float, default=None, metavar="R",
                        help="add a column counting the seeds that end feasible with a final return >= R")


def run(args: argparse.Namespace) -> int:
    """Print the report of ``args.folder``; the exit status of :func:`report_command`."""
    from safe_suite.bench.report import report_command

    return report_command(args.folder, partial=args.partial, claims=args.claims, window=args.window,
                          min_return=args.min_return)
