"""The Lagrangian rule with Adam on the multipliers: PPO-Lag's, and PDO's with ``dual_optimizer="adam"``
(OmniSafe's TRPOLag).

:class:`LagrangeWeighting` is PPO-Lag's rule (Ray, Achiam & Amodei 2019, "Benchmarking Safe
Exploration"; OmniSafe ``omnisafe/common/lagrange.py``): each lambda_i takes one Adam step on the
loss -lambda_i (J_i - d_i), i.e. dual ascent on J_i - d_i, and is clamped at 0; then the step follows
(A_0 - sum_i lambda_i A_i) / (1 + sum_i lambda_i) (OmniSafe ``ppo_lag.py``, ``_compute_adv_surrogate``).
It is a rule of its own rather than :class:`algos.pdo.PDOWeighting` because Adam's normalised step
behaves differently from PDO's plain projected step: lambda moves by about ``lambda_lr`` per
iteration whatever the size of the violation, where PDO moves by dual_lr (J_i - d_i).

Defaults are OmniSafe's ``configs/on-policy/PPOLag.yaml`` ``lagrange_cfgs``: lagrangian_multiplier_init
0.001, lambda_lr 0.035, lambda_optimizer Adam.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from algos.core import StepTarget
from algos.pdo import lagrangian_target, lambda_columns

LAGRANGE_LR = 0.035  # lagrange_cfgs.lambda_lr
LAGRANGE_INIT = 0.001  # lagrange_cfgs.lagrangian_multiplier_init


class LagrangeWeighting:
    """PPO-Lag's rule: weights (1, -lambda) / (1 + sum lambda), each lambda_i by Adam on -lambda_i (J_i - d_i).

    Adam (Kingma & Ba 2015, Algorithm 1, with torch.optim.Adam's defaults betas (0.9, 0.999),
    eps 1e-8 and its arrangement of the bias corrections), then lambda_i <- max(0, lambda_i), as
    OmniSafe's ``Lagrange.update_lagrange_multiplier`` (its moments are not reset by the clamp).
    """

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, lambda_lr: float = LAGRANGE_LR,
                 initial_lambda: float = LAGRANGE_INIT, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        if not (math.isfinite(lambda_lr) and lambda_lr >= 0):
            raise ValueError(f"lambda_lr must be a non-negative number, got {lambda_lr!r}")
        if not (math.isfinite(initial_lambda) and initial_lambda >= 0):
            raise ValueError(f"initial_lambda must be a non-negative number, got {initial_lambda!r}")
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.lambda_lr = float(lambda_lr)
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(eps)
        p = len(self.cost_names)
        self.lambdas = np.full(p, float(initial_lambda))
        self.first_moment = np.zeros(p)
        self.second_moment = np.zeros(p)
        self.steps = 0

    def update(self, estimates: np.ndarray) -> np.ndarray:
        """One Adam step on the loss -lambda . (J - d), then the projection onto lambda >= 0."""
        gradient = -(np.asarray(estimates, dtype=np.float64) - self.cost_limits)
        beta1, beta2 = self.betas
        self.steps += 1
        self.first_moment = beta1 * self.first_moment + (1.0 - beta1) * gradient
        self.second_moment = beta2 * self.second_moment + (1.0 - beta2) * gradient * gradient
        step_size = self.lambda_lr / (1.0 - beta1**self.steps)
        denominator = np.sqrt(self.second_moment) / math.sqrt(1.0 - beta2**self.steps) + self.eps
        self.lambdas = np.maximum(0.0, self.lambdas - step_size * self.first_moment / denominator)
        return self.lambdas

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        self.update(estimates)
        return lagrangian_target(self.lambdas)

    def columns(self) -> dict[str, float | str]:
        return lambda_columns(self.cost_names, self.lambdas)

    def state_dict(self) -> dict:
        return {"lambdas": self.lambdas.tolist(), "first_moment": self.first_moment.tolist(),
                "second_moment": self.second_moment.tolist(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.lambdas = np.asarray(state["lambdas"], dtype=np.float64)
        self.first_moment = np.asarray(state["first_moment"], dtype=np.float64)
        self.second_moment = np.asarray(state["second_moment"], dtype=np.float64)
        self.steps = int(state["steps"])
