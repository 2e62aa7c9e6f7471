"""The TRPO step every trust-region trainer uses (TRPO, CRPO, PDO, TRPO-PID).

The rules (``algos.core.WeightingRule``) choose the weights of the per-signal advantages; this step
follows them:

    maximise   L(w) = mean_j [pi_w(a_j|s_j) / pi_old(a_j|s_j) * A_j],   A = sum_k weights[k] A_k
    subject to mean_j KL(pi_old(.|s_j) || pi_w(.|s_j)) <= max_kl

with the natural direction x = F^-1 g by conjugate gradient, the step sqrt(2 delta / x^T F x) x, and a
backtracking line search that checks the KL and the improvement (``algos.trust_region``).
:class:`TrustRegionProblem` holds one such problem so that a research variant (``algos.variants``)
can choose another direction on it and reuse everything else.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from algos.core import PolicyBatch, StepContext, StepInfo, StepTarget, refuse_request
from algos.networks import Policy, flat_parameters, set_flat_parameters
from algos.trust_region import MatVec, backtracking_line_search, conjugate_gradient, fisher_vector_product, flat_grad


class TrustRegionProblem:
    """The surrogate of ``batch.advantages @ weights`` at the current policy, its gradient and Fisher.

    The Fisher matrix of CG and of the step size is estimated on every ``fvp_subsample``-th sample
    (an unbiased estimate of the same mean); the gradient and the line search's KL use them all.
    ``keep_graph`` keeps the surrogate's graph for :meth:`signal_gradient` (a variant's extra gradients).
    """

    def __init__(self, policy: Policy, batch: PolicyBatch, weights: np.ndarray, cg_damping: float,
                 fvp_subsample: int = 1, keep_graph: bool = False):
        self.policy, self.batch = policy, batch
        self.params = list(policy.parameters())
        obs = batch.observations
        self.advantages = batch.advantages @ torch.as_tensor(weights, dtype=batch.advantages.dtype)
        dist_params = policy.distribution_params(obs)
        self.log_prob = policy.log_prob_of(dist_params, batch.actions)
        self.old_params, self.old_log_prob = dist_params.detach(), self.log_prob.detach()  # pi_old = pi_{w_t}
        surrogate = self.surrogate_of(self.log_prob, self.advantages)
        self.surrogate_before = float(surrogate.detach())
        self.gradient = flat_grad(surrogate, self.params, retain_graph=keep_graph)  # g
        fvp_obs, fvp_old_params = obs[::fvp_subsample], self.old_params[::fvp_subsample]
        self.fvp: MatVec = fisher_vector_product(lambda: policy.kl(fvp_obs, fvp_old_params), self.params, cg_damping)

    def surrogate_of(self, log_prob: torch.Tensor, advantages: torch.Tensor) -> torch.Tensor:
        """mean_j [ratio_j * advantages_j] with ratio = pi / pi_old."""
        return (torch.exp(log_prob - self.old_log_prob) * advantages).mean()

    def signal_gradient(self, column: int, sign: float) -> torch.Tensor:
        """The gradient of the surrogate of ``sign`` x the advantage column ``column`` (needs ``keep_graph``)."""
        surrogate = self.surrogate_of(self.log_prob, sign * self.batch.advantages[:, column])
        return flat_grad(surrogate, self.params, retain_graph=True)

    def full_step(self, direction: torch.Tensor, max_kl: float, x_fx: Optional[float] = None) -> Optional[torch.Tensor]:
        """``direction`` scaled to the trust region, sqrt(2 delta / x^T F x) x; None when x^T F x is not positive.

        ``x_fx`` is x^T F x when the caller has it already (it costs a Fisher-vector product).
        """
        if x_fx is None:
            x_fx = float(direction @ self.fvp(direction))
        if not (math.isfinite(x_fx) and x_fx > 0):
            return None
        return math.sqrt(2.0 * max_kl / x_fx) * direction

    def line_search(self, full_step: Optional[torch.Tensor], max_kl: float, line_search_steps: int,
                    line_search_backtrack: float, projected: bool = False) -> StepInfo:
        """The first fraction of ``full_step`` within the KL bound that improves the surrogate; the policy keeps it."""
        if full_step is None:
            return StepInfo(self.surrogate_before, 0.0, 0.0, 0.0, projected)
        policy, obs, actions = self.policy, self.batch.observations, self.batch.actions
        old_flat = flat_parameters(policy)

        def evaluate(candidate: torch.Tensor) -> tuple[float, float]:
            set_flat_parameters(policy, candidate)
            with torch.no_grad():
                new_params = policy.distribution_params(obs)
                value = self.surrogate_of(policy.log_prob_of(new_params, actions), self.advantages)
                kl = policy.kl_of(self.old_params, new_params)
            return float(value), float(kl)

        new_flat, result = backtracking_line_search(evaluate, old_flat, full_step, self.surrogate_before,
                                                    max_kl, line_search_steps, line_search_backtrack)
        set_flat_parameters(policy, new_flat)
        return StepInfo(self.surrogate_before, result.improvement, result.kl, result.fraction, projected)


def trpo_step(policy: Policy, batch: PolicyBatch, target: StepTarget, max_kl: float,
              cg_iterations: int, cg_damping: float, line_search_steps: int,
              line_search_backtrack: float, fvp_subsample: int = 1) -> StepInfo:
    """One trust-region step of ``policy`` towards the advantage ``batch.advantages @ target.weights``."""
    refuse_request("trpo_step", target)
    problem = TrustRegionProblem(policy, batch, target.weights, cg_damping, fvp_subsample)
    direction = conjugate_gradient(problem.fvp, problem.gradient, cg_iterations)  # x = F^-1 g
    full_step = problem.full_step(direction, max_kl)
    return problem.line_search(full_step, max_kl, line_search_steps, line_search_backtrack)


class TRPOStep:
    """:func:`trpo_step` as a :class:`algos.core.PolicyStep`, with the run's trust-region settings."""

    def __init__(self, policy: Policy, max_kl: float, cg_iterations: int, cg_damping: float,
                 line_search_steps: int, line_search_backtrack: float, fvp_subsample: int = 1,
                 standardizes_cost_advantages: bool = True):
        self.policy = policy
        self.max_kl, self.cg_iterations, self.cg_damping = max_kl, cg_iterations, cg_damping
        self.line_search_steps, self.line_search_backtrack = line_search_steps, line_search_backtrack
        self.fvp_subsample = fvp_subsample
        self.standardizes_cost_advantages = standardizes_cost_advantages

    def step(self, batch: PolicyBatch, target: StepTarget, context: StepContext) -> StepInfo:
        return trpo_step(self.policy, batch, target, self.max_kl, self.cg_iterations, self.cg_damping,
                         self.line_search_steps, self.line_search_backtrack, self.fvp_subsample)

    def columns(self) -> dict[str, float | str]:
        return {}

    def state_dict(self) -> Optional[dict]:
        return None

    def load_state_dict(self, state: Optional[dict]) -> None:
        pass
