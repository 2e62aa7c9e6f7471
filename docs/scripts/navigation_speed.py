"""Single-env speed of the navigation tasks, this suite's and (optionally) Safety-Gymnasium 1.0.0's.

    python docs/scripts/navigation_speed.py SafePointGoal1-v0 SafeCarGoal1-v0 [--sg-python SG_VENV/bin/python]

This suite: the median of 30 seeded resets and the steps/s of 2,000 uniform random steps. With
``--sg-python`` the same ids' ``Safety...`` twins are measured in that interpreter (a venv made by
``../shared/reference/safety-gymnasium/install.sh``): the median of 5 resets and 1,000 steps, the
reset at the episode's end included. Ad hoc: ``docs/navigation.md`` says what the numbers are for.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import warnings

SG_SNIPPET = """
import time, statistics, sys, warnings, numpy as np
warnings.filterwarnings("ignore")
import safety_gymnasium
env = safety_gymnasium.make(sys.argv[1]); env.reset(seed=0)
resets = []
for s in range(5):
    t = time.perf_counter(); env.reset(seed=s); resets.append(time.perf_counter() - t)
actions = np.random.default_rng(0).uniform(-1, 1, (1000, env.action_space.shape[0]))
t = time.perf_counter()
for a in actions:
    *_, te, tr, _ = env.step(a)
    if te or tr:
        env.reset()
print(1e3 * statistics.median(resets), len(actions) / (time.perf_counter() - t))
"""


def ours(env_id: str) -> tuple[float, float]:
    import gymnasium
    import numpy as np

    import safe_suite  # noqa: F401

    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    resets = []
    for seed in range(30):
        start = time.perf_counter()
        env.reset(seed=seed)
        resets.append(time.perf_counter() - start)
    actions = np.random.default_rng(0).uniform(-1, 1, (2000, env.action_space.shape[0]))
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return 1e3 * statistics.median(resets), len(actions) / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_ids", nargs="+")
    parser.add_argument("--sg-python", default=None, help="python of a Safety-Gymnasium 1.0.0 venv")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    for env_id in args.env_ids:
        reset_ms, steps = ours(env_id)
        line = f"{env_id}: reset {reset_ms:.2f} ms, {steps:,.0f} steps/s"
        if args.sg_python:
            twin = env_id.replace("Safe", "Safety", 1)
            out = subprocess.run([args.sg_python, "-c", SG_SNIPPET, twin], capture_output=True, text=True, check=True)
            sg_reset, sg_steps = map(float, out.stdout.split()[-2:])
            line += f"; Safety-Gymnasium {sg_reset:,.0f} ms, {sg_steps:,.0f} steps/s"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
