"""``safe-suite eval``: a saved policy (``checkpoint.pt``, ``policy_out.pt`` or a run folder) on fresh episodes.

Torch and the trainers are imported inside :func:`run`. Bad arguments, and a file that cannot be
evaluated, end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse

from safe_suite.cli._common import fail

HELP = "evaluate a checkpoint's policy"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``eval``'s options to ``parser``."""
    parser.add_argument("--checkpoint", required=True, metavar="PATH",
                        help="checkpoint.pt or policy_out.pt of a run folder (or the folder itself)")
    parser.add_argument("--episodes", type=int, default=10, metavar="N",
                        help="episodes to run (default %(default)s)")
    parser.add_argument("--seed", type=int, default=12345, help="seed of the episodes (default %(default)s)")
    parser.add_argument("--deterministic", action="store_true",
                        help="take the most likely action (the mean for Box) instead of sampling")


def run(args: argparse.Namespace) -> int:
    """Run the episodes and print their return and costs against the limits; 0, or 2 for a bad argument."""
    if args.episodes < 1:
        return fail("safe-suite", f"--episodes must be a positive integer, got {args.episodes}")
    from algos.config import ConfigError
    from algos.evaluate import evaluate_checkpoint, format_evaluation
    from algos.run_folder import RunFolderError
    from algos.train import TrainingError

    try:
        result = evaluate_checkpoint(args.checkpoint, args.episodes, args.seed, args.deterministic)
    except (ConfigError, TrainingError, FileNotFoundError, RunFolderError) as error:
        return fail("safe-suite", str(error))  # a file that cannot be evaluated is a bad --checkpoint
    print(format_evaluation(result))
    return 0
