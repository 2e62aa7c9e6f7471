"""``safe-suite report``: a bench folder's table, ``summary.json`` / ``summary.csv`` and figures, from the folder alone.

The report composes four modules, each with one job and none importing this one:

* :mod:`safe_suite.bench.data`: which run folders are counted (and why the others are not), and their numbers;
* :mod:`safe_suite.bench.summaries`: the statistics over seeds (final return and costs, feasibility);
* :mod:`safe_suite.bench.tables`: the terminal table and its notes, ``summary.json`` and ``summary.csv``;
* :mod:`safe_suite.bench.figures`: the matplotlib figures (PNG and PDF);

and, with ``--claims``, :mod:`safe_suite.bench.claims`. ``report`` exits 1 when some run is not
counted, unless ``--partial`` accepts that (:func:`report_command`).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from algos.run_folder import RunFolderError
from safe_suite.bench.claims import claims_for_runs
from safe_suite.bench.data import NotCounted, NothingToReport, RunData, load_bench
from safe_suite.bench.figures import plot_figures
from safe_suite.bench.summaries import WINDOW, GroupSummary, summarize
from safe_suite.bench.tables import SUMMARY_CSV, SUMMARY_JSON, format_notes, format_table, write_summaries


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
        print()
        print("the paper's claims (Section 5, Appendix A) on these runs:")
        print(claims_for_runs(report.runs))
    if report.exit_code:
        print(f"{name}: {len(report.not_counted)} folder(s) not counted (listed under the table); the report "
              f"covers the other {len(report.runs)} run(s); pass --partial to accept that", file=sys.stderr)
    return report.exit_code
