"""One TRPO update: the policy step every trainer uses, and the critic fit.

The seam between the trainers is :class:`StepTarget`: TRPO, CRPO and PDO differ only in the weights
with which the step combines the per-signal advantages (reward, cost_1, ..., cost_p), chosen by
their :class:`WeightingRule` (``RewardOnly`` below, ``crpo.CRPOWeighting``, ``pdo.PDOWeighting``).
Everything else — the surrogate, the natural direction, the step size, the line search — is
:func:`trpo_step`.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Protocol

import numpy as np
import torch

from algos.networks import CriticEnsemble, Policy, flat_parameters, set_flat_parameters
from algos.trust_region import backtracking_line_search, conjugate_gradient, fisher_vector_product, flat_grad


class StepTarget(NamedTuple):
    """What one policy step follows: the advantage ``A = sum_k weights[k] * A_k``.

    k = 0 is the reward, k = 1..p the costs: TRPO and a CRPO reward step use (1, 0, .., 0), a CRPO
    cost step on constraint i uses -e_i (descend J_i), PDO uses (1, -lambda_1, .., -lambda_p) / (1 + sum lambda).
    """

    weights: np.ndarray
    """(1 + p,) weights of the reward and cost advantages."""
    label: str = "reward"
    """What the step targets, for metrics.csv: 'reward', a cost name, or 'lagrangian'."""
    preserve_reward: bool = False
    """Project out of the natural direction the part that lowers the reward to first order
    (CRPO rectification='projected', this suite's variant, not the paper's)."""
    keep_as_output: bool = False
    """The policy before this step becomes the algorithm's output policy (CRPO's w_out)."""


class WeightingRule(Protocol):
    """The seam between the trainers: the batch's constraint estimates J_i -> the step's target."""

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        """The step for this iteration; ``rng`` is the iteration's own generator (CRPO's draws)."""
        ...

    def columns(self) -> dict[str, float | str]:
        """The rule's metrics.csv columns after the last ``target`` (crpo_target, lambda_<name>)."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class RewardOnly:
    """TRPO's rule: always the reward (costs are still measured and logged)."""

    def __init__(self, num_costs: int):
        self.num_costs = num_costs

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        weights = np.zeros(1 + self.num_costs)
        weights[0] = 1.0
        return StepTarget(weights)

    def columns(self) -> dict[str, float | str]:
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class PolicyBatch(NamedTuple):
    """Flattened batch for the policy step: B = T * N samples."""

    observations: torch.Tensor  # (B, obs_dim) normalised, float32
    actions: torch.Tensor  # (B,) int64 or (B, action_dim) float32
    advantages: torch.Tensor  # (B, 1 + p) float32, one column per signal


class StepInfo(NamedTuple):
    surrogate: float
    """Surrogate objective at the old policy (the mean weighted advantage), before the step."""
    improvement: float
    """Surrogate gain of the accepted step (0 when no step)."""
    kl: float
    """Mean KL of the accepted step (0 when none)."""
    step_fraction: float
    """Accepted fraction of the full trust-region step (0 = no step)."""
    projected: bool
    """Whether the reward-preserving projection changed the direction."""


def trpo_step(policy: Policy, batch: PolicyBatch, target: StepTarget, max_kl: float,
              cg_iterations: int, cg_damping: float, line_search_steps: int,
              line_search_backtrack: float, fvp_subsample: int = 1) -> StepInfo:
    """One trust-region step of ``policy`` towards the advantage ``batch.advantages @ target.weights``.

    maximise   L(w) = mean_j [pi_w(a_j|s_j) / pi_old(a_j|s_j) * A_j]
    subject to mean_j KL(pi_old(.|s_j) || pi_w(.|s_j)) <= max_kl

    The Fisher matrix of CG and of the step size is estimated on every ``fvp_subsample``-th sample
    (an unbiased estimate of the same mean); the gradient and the line search's KL use them all.
    """
    params = [p for p in policy.parameters()]
    obs, actions = batch.observations, batch.actions
    weights = torch.as_tensor(target.weights, dtype=batch.advantages.dtype)
    advantages = batch.advantages @ weights
    dist_params = policy.distribution_params(obs)
    log_prob = policy.log_prob_of(dist_params, actions)
    old_params, old_log_prob = dist_params.detach(), log_prob.detach()  # pi_old = pi_{w_t}

    def surrogate_of(log_prob: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
        return (torch.exp(log_prob - old_log_prob) * adv).mean()

    surrogate = surrogate_of(log_prob, advantages)
    gradient = flat_grad(surrogate, params, retain_graph=target.preserve_reward)
    fvp_obs, fvp_old_params = obs[::fvp_subsample], old_params[::fvp_subsample]
    fvp = fisher_vector_product(lambda: policy.kl(fvp_obs, fvp_old_params), params, cg_damping)
    direction = conjugate_gradient(fvp, gradient, cg_iterations)  # x = F^-1 g

    projected = False
    if target.preserve_reward:
        # Reward-preserving rectification: with x_r = F^-1 g_r the natural reward direction, remove
        # from x its component along x_r when the step would lower the reward to first order
        # (g_r . x < 0), so that g_r . x_new = 0. The result is still a descent direction of the
        # cost (g . x_new >= 0 by Cauchy-Schwarz in the F^-1 metric).
        reward_gradient = flat_grad(surrogate_of(log_prob, batch.advantages[:, 0]), params)
        reward_direction = conjugate_gradient(fvp, reward_gradient, cg_iterations)
        reward_change = reward_gradient @ direction
        if reward_change < 0:
            direction = direction - (reward_change / (reward_gradient @ reward_direction)) * reward_direction
            projected = True

    surrogate_before = float(surrogate.detach())
    x_fx = float(direction @ fvp(direction))
    if not (math.isfinite(x_fx) and x_fx > 0):
        return StepInfo(surrogate_before, 0.0, 0.0, 0.0, projected)
    full_step = math.sqrt(2.0 * max_kl / x_fx) * direction  # step size sqrt(2 delta / x^T F x)

    old_flat = flat_parameters(policy)

    def evaluate(candidate: torch.Tensor) -> tuple[float, float]:
        set_flat_parameters(policy, candidate)
        with torch.no_grad():
            new_params = policy.distribution_params(obs)
            value = surrogate_of(policy.log_prob_of(new_params, actions), advantages)
            kl = policy.kl_of(old_params, new_params)
        return float(value), float(kl)

    new_flat, result = backtracking_line_search(evaluate, old_flat, full_step, surrogate_before,
                                                max_kl, line_search_steps, line_search_backtrack)
    set_flat_parameters(policy, new_flat)
    return StepInfo(surrogate_before, result.improvement, result.kl, result.fraction, projected)


def fit_critics(critics: CriticEnsemble, optimizer: torch.optim.Optimizer,
                observations: torch.Tensor, targets: torch.Tensor, epochs: int, minibatch: int,
                generator: torch.Generator) -> float:
    """Regress every critic on its targets, (B, K), with a few epochs of shuffled minibatches.

    Returns the mean squared error per critic over the batch before fitting (summed over critics).
    """
    num_samples = observations.shape[0]
    with torch.no_grad():
        loss_before = float((critics(observations) - targets).pow(2).mean(0).sum())
    for _ in range(epochs):
        order = torch.randperm(num_samples, generator=generator)
        for start in range(0, num_samples, minibatch):
            index = order[start:start + minibatch]
            # Sum over critics of each critic's own MSE: the critics share no parameter, so this
            # trains each on its own loss.
            loss = (critics(observations[index]) - targets[index]).pow(2).mean(0).sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return loss_before


def standardize(advantages: np.ndarray, columns: Optional[slice] = None) -> np.ndarray:
    """Scale each column (signal) to mean 0 and std 1 over the batch (a constant column becomes 0)."""
    result = advantages.copy()
    selected = result[:, columns] if columns is not None else result
    mean = selected.mean(0)
    std = selected.std(0)
    scaled = (selected - mean) / np.where(std > 1e-8, std, 1.0)
    if columns is not None:
        result[:, columns] = scaled
    else:
        result = scaled
    return result
