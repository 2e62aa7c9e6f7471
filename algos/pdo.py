"""PDO's weighting rule: primal-dual optimisation with projected dual ascent.

The policy step follows the Lagrangian advantage A_0 - sum_i lambda_i A_i (scaled by
1 / (1 + sum_i lambda_i), which changes no TRPO direction, only keeps the advantage's scale); the
multipliers start at 0 and take one projected ascent step per iteration on the batch's estimates,
lambda_i <- max(0, lambda_i + dual_lr (J_i - d_i)), before the policy step (Achiam et al. 2017,
Section 10.3.3, which the CRPO paper's Appendix A cites for PDO).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from algos.core import StepTarget


def dual_ascent(lambdas: np.ndarray, estimates: np.ndarray, limits: np.ndarray,
                dual_lr: float) -> np.ndarray:
    """One projected step: lambda_i <- max(0, lambda_i + dual_lr (J_i - d_i))."""
    return np.maximum(0.0, lambdas + dual_lr * (np.asarray(estimates) - np.asarray(limits)))


def lagrangian_target(lambdas: np.ndarray) -> StepTarget:
    """The step on (A_0 - sum_i lambda_i A_i) / (1 + sum_i lambda_i): PDO's, PID-Lagrangian's and PPO-Lag's."""
    return StepTarget(np.concatenate([[1.0], -lambdas]) / (1.0 + lambdas.sum()), label="lagrangian")


def lambda_columns(cost_names: Sequence[str], lambdas: np.ndarray) -> dict[str, float | str]:
    """metrics.csv's ``lambda_<name>`` columns."""
    return {f"lambda_{name}": float(value) for name, value in zip(cost_names, lambdas)}


class PDOWeighting:
    """Lagrangian weights (1, -lambda_1, .., -lambda_p) / (1 + sum lambda), lambda by dual ascent."""

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, dual_lr: float):
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.dual_lr = dual_lr
        self.lambdas = np.zeros(len(self.cost_names))

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        self.lambdas = dual_ascent(self.lambdas, estimates, self.cost_limits, self.dual_lr)
        return lagrangian_target(self.lambdas)

    def columns(self) -> dict[str, float | str]:
        return lambda_columns(self.cost_names, self.lambdas)

    def state_dict(self) -> dict:
        return {"lambdas": [float(v) for v in self.lambdas]}

    def load_state_dict(self, state: dict) -> None:
        self.lambdas = np.asarray(state["lambdas"], dtype=np.float64)
