"""CRPO's weighting rule: Algorithm 1 of Xu, Liang & Lan (ICML 2021), lines 4-10.

Each iteration the trainer estimates every constraint J_i from the batch (line 4) and asks
:meth:`CRPOWeighting.target` which objective the TRPO step follows:

- all J_i <= d_i + eta (line 5): w_t joins N_0 (line 6) and the step maximises the reward (line 7);
- else one violated constraint i_t is chosen (line 9) and the step minimises J_{i_t} (line 10).

The output w_out is uniform over N_0 (line 13). Reservoir sampling keeps it in O(1) memory: the
k-th member of N_0 replaces the kept one with probability 1/k, which leaves each of the k members
kept with probability 1/k.

This suite's research variants of the step (the projected rectification and its options) are
in ``algos.variants.crpo_projected``, composed onto this rule; this module is the paper's.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from algos.constraint_choice import choose_constraint
from algos.core import StepTarget

__all__ = ["CRPOWeighting", "choose_constraint"]


class CRPOWeighting:
    """Reward step when every constraint holds within eta, else a step lowering one violated cost."""

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, eta: float, rule: str):
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.eta = eta
        self.rule = rule
        self.n0_size = 0  # |N_0|, the iterations that took a reward step
        self.last_label = ""
        self.last_violated: Optional[int] = None  # i_t of the last target (None: a reward step)

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        weights = np.zeros(1 + len(self.cost_names))
        violated = choose_constraint(estimates, self.cost_limits, self.eta, self.rule, rng)
        self.last_violated = violated
        if violated is None:
            self.n0_size += 1  # line 6: w_t joins N_0
            keep = rng.random() < 1.0 / self.n0_size  # reservoir sampling of w_out (line 13)
            weights[0] = 1.0  # line 7: maximise J_0
            target = StepTarget(weights, label="reward", keep_as_output=keep)
        else:
            weights[1 + violated] = -1.0  # line 10: minimise J_{i_t}
            target = StepTarget(weights, label=self.cost_names[violated])
        self.last_label = target.label
        return target

    def columns(self) -> dict[str, float | str]:
        return {"crpo_target": self.last_label}

    def state_dict(self) -> dict:
        return {"n0_size": self.n0_size}

    def load_state_dict(self, state: dict) -> None:
        self.n0_size = int(state["n0_size"])
