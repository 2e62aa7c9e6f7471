"""CRPO's weighting rule: Algorithm 1 of Xu, Liang & Lan (ICML 2021), lines 4-10.

Each iteration the trainer estimates every constraint J_i from the batch (line 4) and asks
:meth:`CRPOWeighting.target` which objective the TRPO step follows:

- all J_i <= d_i + eta (line 5): w_t joins N_0 (line 6) and the step maximises the reward (line 7);
- else one violated constraint i_t is chosen (line 9) and the step minimises J_{i_t} (line 10).

The output w_out is uniform over N_0 (line 13). Reservoir sampling keeps it in O(1) memory: the
k-th member of N_0 replaces the kept one with probability 1/k, which leaves each of the k members
kept with probability 1/k.

``rectification="projected"`` is this suite's variant, not the paper's: no step may make worse, to
first order, what the other steps are there to protect. A cost step keeps only the part of its
natural direction that neither lowers the reward nor raises another cost near its limit
(J_j > d_j - b, the band b = eta unless ``projection_band`` sets it); a reward step (taken while
every J_i <= d_i + eta) does not raise a cost near its limit. ``trpo_step`` does the projection,
in the Fisher metric. With ``projection_slack`` s > 0 a protected cost below its limit may rise by
s (d_j - J_j) to first order (CPO's linearised constraint in place of the cone).
``docs/crpo_cartpole.md`` says why the variant exists, ``docs/crpo_projected.md`` why it protects
more than the reward.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from algos.constraint_choice import choose_constraint
from algos.trpo import StepTarget

__all__ = ["CRPOWeighting", "choose_constraint"]


class CRPOWeighting:
    """Reward step when every constraint holds within eta, else a step lowering one violated cost."""

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, eta: float, rule: str,
                 rectification: str, min_kept: float = 0.0, band: float | None = None, slack: float = 0.0,
                 correction: float | None = None):
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.eta = eta
        self.rule = rule
        self.rectification = rectification
        self.min_kept = min_kept
        self.band = eta if band is None else band
        self.slack = slack
        self.correction = correction
        self.n0_size = 0  # |N_0|, the iterations that took a reward step
        self.last_label = ""

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        weights = np.zeros(1 + len(self.cost_names))
        violated = choose_constraint(estimates, self.cost_limits, self.eta, self.rule, rng)
        projected = self.rectification == "projected"
        # The projected variant's protected costs: those within the band (eta unless projection_band
        # sets it) of their limits or above, the target excepted (docs/crpo_projected.md: protecting
        # only those above d_i lets a reward step or another cost's step push them over, and the
        # next step must undo it).
        near = np.flatnonzero(np.asarray(estimates) > self.cost_limits - self.band)
        over = tuple(int(i) for i in near if i != violated) if projected else ()
        # projection_slack s: a protected cost below its limit may rise by s (d_j - J_j) to first order.
        room = tuple(self.slack * max(0.0, float(self.cost_limits[j] - estimates[j])) for j in over) \
            if self.slack > 0 else ()
        if violated is None:
            self.n0_size += 1  # line 6: w_t joins N_0
            keep = rng.random() < 1.0 / self.n0_size  # reservoir sampling of w_out (line 13)
            weights[0] = 1.0  # line 7: maximise J_0
            target = StepTarget(weights, label="reward", preserve_costs=over, keep_as_output=keep,
                                min_kept=self.min_kept, cost_slack=room)
        else:
            weights[1 + violated] = -1.0  # line 10: minimise J_{i_t}
            # cost_step_correction k: lower J_i by at most k (J_i - d_i) to first order.
            excess = float(estimates[violated] - self.cost_limits[violated])
            correction = None if self.correction is None else (int(violated), self.correction * excess)
            target = StepTarget(weights, label=self.cost_names[violated], preserve_reward=projected,
                                preserve_costs=over, min_kept=self.min_kept, cost_slack=room,
                                correction=correction)
        self.last_label = target.label
        return target

    def columns(self) -> dict[str, float | str]:
        return {"crpo_target": self.last_label}

    def state_dict(self) -> dict:
        return {"n0_size": self.n0_size}

    def load_state_dict(self, state: dict) -> None:
        self.n0_size = int(state["n0_size"])
