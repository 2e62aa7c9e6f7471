"""Helpers shared by the ``safe-suite`` commands: the one-line error, argparse types, a recording's free name."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional


def velocity_robots() -> list[str]:
    """The robots of the registered velocity ids (``SafeHopperVelocity-v0`` -> ``Hopper``), in registry order."""
    from safe_suite import ENV_IDS

    return [env_id[len("Safe"):-len("Velocity-v0")] for env_id in ENV_IDS if env_id.endswith("Velocity-v0")]


def fail(prefix: str, message: str, status: int = 2) -> int:
    """Print ``<prefix>: error: <message>`` as one line on stderr; return ``status`` (2: bad arguments)."""
    print(f"{prefix}: error: {message}", file=sys.stderr)
    return status


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def keep_earlier_recording(mode: Optional[str]) -> tuple[Optional[str], str]:
    """``save:PATH`` never overwrites: an existing PATH keeps it, and the new recording goes beside it
    as ``PATH-2.rrd`` (``-3``, ...). Returns the mode to use and a note for the user ('' if none).

    ``train --rerun save:PATH`` and ``record --out PATH`` both pick their file here.
    """
    if mode is None or not mode.startswith("save:"):
        return mode, ""
    from algos.run_folder import next_free_path

    path = Path(mode[len("save:"):])
    free = next_free_path(path)
    if free == path:
        return mode, ""
    return f"save:{free}", f"{path} exists and is kept; this recording goes to {free}"
