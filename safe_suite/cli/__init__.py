"""The ``safe-suite`` command line: the one dispatcher of its commands.

Each command is a module of this package (``safe_suite.cli.<command>``) exposing the same three
names: ``HELP`` (one line for the command list), ``add_arguments(parser)`` and ``run(args) -> int``
(the exit status). Only the chosen command's options are built, and the command modules import
their heavy dependencies (torch, mujoco, matplotlib) inside those functions, so ``safe-suite --help``
stays fast.

Conventions: bad arguments end with a one-line error and exit status 2 (argparse's), never a
traceback; Ctrl-C is one line and 130; a closed stdout (``safe-suite report DIR | head -1``) ends
quietly with 141 (128 + SIGPIPE, as a shell reports a process killed by it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import textwrap
from types import ModuleType
from typing import Sequence

COMMANDS = ("bench", "envs", "eval", "perf", "record", "report", "theory", "train")
"""The subcommands, each the module ``safe_suite.cli.<name>``, listed in this order."""
EXIT_BROKEN_PIPE = 141
"""Exit status when stdout was closed by its reader: 128 + SIGPIPE."""


def command_module(name: str) -> ModuleType:
    """The module of the command ``name`` (one of :data:`COMMANDS`)."""
    return importlib.import_module(f"{__name__}.{name}")


def description() -> str:
    """The top-level ``--help`` text: the suite's envs and algorithms, read from the registry and ``algos.config``."""
    from algos.config import ALGORITHMS
    from safe_suite import ENV_IDS
    from safe_suite.cli._common import velocity_robots

    robots = velocity_robots()
    summary = (f"MuJoCo safe-RL benchmark suite: constrained CartPole and Acrobot (discrete and continuous "
               f"actions) and velocity-constrained robots ({', '.join(robots)}), trained by "
               f"{', '.join(ALGORITHMS)}; a tabular CMDP testbed (theory).")
    envs = f"env ids: {', '.join(ENV_IDS)} (safe-suite envs: their actions, episode limits, costs and limits)."
    return "\n\n".join(textwrap.fill(text, 100) for text in (summary, envs))


def _version() -> str:
    from safe_suite import __version__

    return __version__


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The command named in ``argv``: the first argument that is not an option (the top level takes no values)."""
    for argument in argv:
        if not argument.startswith("-"):
            return argument if argument in COMMANDS else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``safe-suite`` parser: every command listed with its ``HELP``, and only ``command``'s options
    added (none for None: the top-level ``--help`` and ``--version`` need none)."""
    parser = argparse.ArgumentParser(prog="safe-suite", description=description(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"safe-suite {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = command_module(name)
        subparser = subparsers.add_parser(name, help=module.HELP, description=module.HELP)
        if name == command:
            module.add_arguments(subparser)
    return parser


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit does not fail again (the Python docs' recipe
    for SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout without a file descriptor (captured): nothing to redirect
        pass


def _run(argv: Sequence[str]) -> int:
    parser = build_parser(_chosen_command(argv))
    args = parser.parse_args(argv)
    try:
        return int(command_module(args.command).run(args) or 0)
    except KeyboardInterrupt:
        print(f"safe-suite {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``safe-suite`` with ``argv`` (default ``sys.argv[1:]``); return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        try:
            status = _run(argv)
        except SystemExit:  # --help, --version, a usage error: printed already; flush while we can catch it
            sys.stdout.flush()
            raise
        sys.stdout.flush()  # a reader that closed early shows here, not in the interpreter's exit
        return status
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
