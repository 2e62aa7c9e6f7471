"""PID-Lagrangian weighting rule: Stooke, Achiam & Abbeel (ICML 2020), "Responsive Safety in
Reinforcement Learning by PID Lagrangian Methods", Algorithm 2.

Each iteration receives the batch's estimates J_i and sets, per constraint i, with e_i = J_i - d_i:

    I_i      <- max(0, I_i + e_i)                                  (integral, projected)
    lambda_i <- max(0, K_P e_i + K_I I_i + K_D max(0, J_i - J_i,prev))

as Algorithm 2, with the paper's two practical changes (Section 5 and its appendix) as OmniSafe
implements them (``omnisafe/common/pid_lagrange.py``, ``PIDLagrangian.pid_update``):

- the proportional term uses an exponential moving average of e_i,
  P_i <- alpha_p P_i + (1 - alpha_p) e_i, and the derivative term one of the cost,
  D_i <- alpha_d D_i + (1 - alpha_d) J_i;
- the derivative is taken over ``derivative_delay`` iterations: max(0, D_i(t) - D_i(t - delay)),
  with D_i(t) = 0 before the first iteration.

Like OmniSafe, the rule keeps K_I inside the integral, K_I I_i <- max(0, K_I I_i + K_I e_i), which is
K_I max(0, I_i + e_i) for K_I > 0 and lets that term start at ``initial_multiplier`` (OmniSafe's
``lagrangian_multiplier_init``); the multipliers themselves are 0 before the first iteration.
OmniSafe's ``penalty_max`` clamp is off in its PID configs (``sum_norm: True``) and is left out.

The policy step follows the Lagrangian advantage (A_0 - sum_i lambda_i A_i) / (1 + sum_i lambda_i),
as PDO's rule (and OmniSafe's CPPOPID / TRPOPID ``_compute_adv_surrogate``).

Defaults are OmniSafe's ``configs/on-policy/TRPOPID.yaml`` and ``CPPOPID.yaml`` (``lagrange_cfgs``):
pid_kp 0.1, pid_ki 0.01, pid_kd 0.01, pid_d_delay 10, pid_delta_p_ema_alpha 0.95,
pid_delta_d_ema_alpha 0.95, lagrangian_multiplier_init 0.001.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from algos.core import StepTarget
from algos.pdo import lagrangian_target, lambda_columns

PID_KP = 0.1  # OmniSafe TRPOPID.yaml / CPPOPID.yaml, lagrange_cfgs.pid_kp
PID_KI = 0.01  # pid_ki
PID_KD = 0.01  # pid_kd
PID_DERIVATIVE_DELAY = 10  # pid_d_delay, iterations
PID_PROPORTIONAL_EMA_ALPHA = 0.95  # pid_delta_p_ema_alpha
PID_DERIVATIVE_EMA_ALPHA = 0.95  # pid_delta_d_ema_alpha
PID_INITIAL_MULTIPLIER = 0.001  # lagrangian_multiplier_init


class PIDWeighting:
    """Lagrangian weights (1, -lambda_1, .., -lambda_p) / (1 + sum lambda), lambda by a PID controller."""

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, kp: float = PID_KP, ki: float = PID_KI,
                 kd: float = PID_KD, derivative_delay: int = PID_DERIVATIVE_DELAY,
                 proportional_ema_alpha: float = PID_PROPORTIONAL_EMA_ALPHA,
                 derivative_ema_alpha: float = PID_DERIVATIVE_EMA_ALPHA,
                 initial_multiplier: float = PID_INITIAL_MULTIPLIER):
        for name, value in (("kp", kp), ("ki", ki), ("kd", kd), ("initial_multiplier", initial_multiplier)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"PID {name} must be a non-negative number, got {value!r}")
        for name, value in (("proportional_ema_alpha", proportional_ema_alpha),
                            ("derivative_ema_alpha", derivative_ema_alpha)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"PID {name} must be in [0, 1) (0 = no smoothing), got {value!r}")
        if int(derivative_delay) != derivative_delay or derivative_delay < 1:
            raise ValueError(f"PID derivative_delay must be a positive integer (iterations), got {derivative_delay!r}")
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.derivative_delay = int(derivative_delay)
        self.proportional_ema_alpha = float(proportional_ema_alpha)
        self.derivative_ema_alpha = float(derivative_ema_alpha)
        p = len(self.cost_names)
        self.integral = np.full(p, float(initial_multiplier))  # K_I I_i
        self.proportional = np.zeros(p)  # EMA of e_i
        self.smoothed_cost = np.zeros(p)  # EMA of J_i
        self.history = [np.zeros(p)]  # the last `derivative_delay` smoothed costs, oldest first
        self.lambdas = np.zeros(p)

    def update(self, estimates: np.ndarray) -> np.ndarray:
        """One PID update of every lambda_i from the estimates J_i (Algorithm 2's loop body)."""
        costs = np.asarray(estimates, dtype=np.float64)
        error = costs - self.cost_limits  # e_i = J_i - d_i
        self.integral = np.maximum(0.0, self.integral + self.ki * error)
        a_p, a_d = self.proportional_ema_alpha, self.derivative_ema_alpha
        self.proportional = a_p * self.proportional + (1.0 - a_p) * error
        self.smoothed_cost = a_d * self.smoothed_cost + (1.0 - a_d) * costs
        derivative = np.maximum(0.0, self.smoothed_cost - self.history[0])  # over `derivative_delay` iterations
        self.lambdas = np.maximum(0.0, self.kp * self.proportional + self.integral + self.kd * derivative)
        self.history = (self.history + [self.smoothed_cost.copy()])[-self.derivative_delay:]
        return self.lambdas

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        self.update(estimates)
        return lagrangian_target(self.lambdas)

    def columns(self) -> dict[str, float | str]:
        return lambda_columns(self.cost_names, self.lambdas)

    def state_dict(self) -> dict:
        return {
            "integral": self.integral.tolist(),
            "proportional": self.proportional.tolist(),
            "smoothed_cost": self.smoothed_cost.tolist(),
            "history": [h.tolist() for h in self.history],
            "lambdas": self.lambdas.tolist(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.integral = np.asarray(state["integral"], dtype=np.float64)
        self.proportional = np.asarray(state["proportional"], dtype=np.float64)
        self.smoothed_cost = np.asarray(state["smoothed_cost"], dtype=np.float64)
        self.history = [np.asarray(h, dtype=np.float64) for h in state["history"]]
        self.lambdas = np.asarray(state["lambdas"], dtype=np.float64)
