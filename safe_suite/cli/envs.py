"""``safe-suite envs``: the registered ids with their actions, episode limit, costs and default cost limits.

Each id is made once with ``gymnasium.make`` and closed (about a second for all ten); ``--json``
prints the same rows as a JSON list.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

HELP = "list the registered env ids: actions, episode limit, costs and their default limits"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``envs``' options to ``parser``."""
    parser.add_argument("--json", action="store_true", help="print the rows as a JSON list instead of a table")


def _number(value: float) -> str:
    """``-1`` for -1.0, ``0.4`` for 0.4 (float32 noise rounded away)."""
    return f"{float(value):.6g}"


def describe_space(space: Any) -> str:
    """A short text for an action space: ``Discrete(2)``, ``Box(-1, 1, (3,))``; ``str(space)`` for others."""
    import gymnasium
    import numpy as np

    if isinstance(space, gymnasium.spaces.Discrete):
        return f"Discrete({int(space.n)})" if int(space.start) == 0 else f"Discrete({int(space.n)}, start={int(space.start)})"
    if isinstance(space, gymnasium.spaces.Box):
        low, high = np.unique(space.low), np.unique(space.high)
        if low.size == 1 and high.size == 1:
            shape = "" if space.shape == (1,) else f", {space.shape}"
            return f"Box({_number(low[0])}, {_number(high[0])}{shape})"
        if space.low.ndim == 1:  # per-dimension bounds (the Racecar's throttle and steering)
            lows = ", ".join(_number(v) for v in space.low)
            highs = ", ".join(_number(v) for v in space.high)
            return f"Box([{lows}], [{highs}])"
    return str(space)


def env_rows() -> list[dict[str, Any]]:
    """One row per id of ``safe_suite.ALL_ENV_IDS``: id, action space, episode limit, cost names and default limits."""
    import gymnasium

    import safe_suite

    rows = []
    for env_id in safe_suite.ALL_ENV_IDS:
        env = gymnasium.make(env_id)
        try:
            task = env.unwrapped
            rows.append({
                "id": env_id,
                "actions": describe_space(env.action_space),
                "episode_limit": env.spec.max_episode_steps if env.spec is not None else None,
                "cost_names": list(task.cost_names),
                "cost_limits": [float(limit) for limit in task.cost_limits],
            })
        finally:
            env.close()
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The rows as an aligned table, a header and a rule above them."""
    table = [["id", "actions", "episode limit", "costs", "default limits"]]
    for row in rows:
        limit = row["episode_limit"]
        table.append([row["id"], row["actions"], "none" if limit is None else f"{limit} steps",
                      ", ".join(row["cost_names"]), ", ".join(f"{d:g}" for d in row["cost_limits"])])
    widths = [max(len(line[i]) for line in table) for i in range(len(table[0]))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip() for line in table]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the table (or with ``--json`` the JSON list); 0."""
    rows = env_rows()
    print(json.dumps(rows, indent=2) if args.json else format_rows(rows))
    return 0
