"""The discounted return from the first step of saved policies' episodes, at several discounts.

    python docs/scripts/discounted_returns.py RUN_FOLDER [RUN_FOLDER ...] [--episodes 10]

Each episode e resets with seed 1000 + e and samples the policy's actions (as in training) with seed e;
per policy it prints the mean episode length, the mean of sum_t gamma^t r_t for gamma 0.99, 0.995, 0.999
and 1 (the undiscounted return the tables report), and the mean episode cost. docs/reference.md ("The
falling trap, measured") compares a diving and a hopping Hopper with it.
"""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym
import numpy as np

import safe_suite  # noqa: F401  (registers the ids)
from safe_suite.cli.record import load_policy

GAMMAS = (0.99, 0.995, 0.999, 1.0)


def discounted_returns(path: str, episodes: int) -> np.ndarray:
    """Per episode: its length, its return at each of GAMMAS, its cost (the first constraint's)."""
    rows = []
    for episode in range(episodes):
        policy = load_policy(path, seed=episode, deterministic=False)
        env = gym.make(policy.env_id)
        observation, _ = env.reset(seed=1000 + episode)
        rewards, cost = [], 0.0
        while True:
            observation, reward, terminated, truncated, info = env.step(policy.choose_action(observation))
            rewards.append(reward)
            cost += float(np.atleast_1d(info["costs"])[0]) if "costs" in info else float(info["cost"])
            if terminated or truncated:
                break
        env.close()
        r = np.array(rewards)
        rows.append([len(r)] + [float(np.sum(r * g ** np.arange(len(r)))) for g in GAMMAS] + [cost])
    return np.array(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders (or checkpoint files)")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args(argv)
    for path in args.runs:
        mean = discounted_returns(path, args.episodes).mean(axis=0)
        values = " ".join(f"gamma {g}: {v:,.1f}" for g, v in zip(GAMMAS, mean[1:-1]))
        print(f"{path}: length {mean[0]:,.0f}, {values}, cost {mean[-1]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
