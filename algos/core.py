"""The seams of the trainers: what a weighting rule and a policy step exchange, and nothing else.

One iteration of every algorithm is (``algos.train``): a batch, its advantages (reward and each
cost), the batch's constraint estimates J_i, then

    target = rule.target(J, rng)                   # which advantage to follow (WeightingRule)
    info   = step.step(batch, target, context)     # how to follow it (PolicyStep)

TRPO, CRPO and PDO differ only in the rule (``RewardOnly`` here, ``algos.crpo``, ``algos.pdo``,
``algos.pid``, ``algos.lagrange``); TRPO, CPO and PPO are steps (``algos.trpo``, ``algos.cpo``,
``algos.ppo``). ``algos.registry`` pairs them under the ``--algo`` names. This module imports numpy
and torch only, so every algorithm module can import it and none imports another for its types.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Protocol

import numpy as np
import torch


class StepTarget(NamedTuple):
    """What one policy step follows: the advantage ``A = sum_k weights[k] * A_k``.

    k = 0 is the reward, k = 1..p the costs: TRPO and a CRPO reward step use (1, 0, .., 0), a CRPO
    cost step on constraint i uses -e_i (descend J_i), PDO uses (1, -lambda_1, .., -lambda_p) / (1 + sum lambda).
    """

    weights: np.ndarray
    """(1 + p,) weights of the reward and cost advantages."""
    label: str = "reward"
    """What the step targets, for metrics.csv: 'reward', a cost name, or 'lagrangian'."""
    keep_as_output: bool = False
    """The policy before this step becomes the algorithm's output policy (CRPO's w_out)."""
    request: Optional[Any] = None
    """What a research variant's rule asks of its own step beyond the weights (``algos.variants``);
    None on every path of the papers. A step that cannot honour a request refuses it."""


class WeightingRule(Protocol):
    """The batch's constraint estimates J_i -> the step's target."""

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        """The step for this iteration; ``rng`` is the iteration's own generator (CRPO's draws)."""
        ...

    def columns(self) -> dict[str, float | str]:
        """The rule's metrics.csv columns after the last ``target`` (crpo_target, lambda_<name>)."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class RewardOnly:
    """TRPO's rule (and CPO's, whose step takes the constraints itself): always the reward."""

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


class StepContext(NamedTuple):
    """What a policy step may read besides the batch and the target."""

    estimates: np.ndarray
    """(p,) the batch's constraint estimates J_i."""
    cost_limits: np.ndarray
    """(p,) the limits d_i."""
    raw_advantages: np.ndarray
    """(B, 1 + p) float64 advantages before any standardisation (``batch.advantages`` may be standardised)."""
    episodes: int
    """Episodes the batch finished (J_i is their mean cost)."""
    generator: torch.Generator
    """The iteration's torch generator (PPO's minibatch order)."""


class StepInfo(NamedTuple):
    """What a step reports; every step's info has at least these fields."""

    surrogate: float
    """Surrogate objective at the old policy (the mean weighted advantage), before the step."""
    improvement: float
    """Surrogate gain of the accepted step (0 when no step)."""
    kl: float
    """Mean KL of the accepted step (0 when none)."""
    step_fraction: float
    """Accepted fraction of the full trust-region step (0 = no step; NaN for PPO, which has no line search)."""
    projected: bool = False
    """Whether a variant's projection changed the step's direction (``algos.variants``)."""


class PolicyStep(Protocol):
    """How the policy follows a target: the TRPO step, CPO's constrained step, PPO-clip epochs.

    A step owns its own state across iterations (PPO: the policy's Adam moments), which the
    checkpoint saves through ``state_dict``.
    """

    standardizes_cost_advantages: bool
    """Whether the batch's cost advantage columns are standardised (mean 0, std 1) before the step
    (the reward column always is)."""

    def step(self, batch: PolicyBatch, target: StepTarget, context: StepContext) -> StepInfo:
        """Update the policy in place; raise ValueError for a target it cannot follow."""
        ...

    def columns(self) -> dict[str, float | str]:
        """The step's metrics.csv columns after the last ``step`` (cpo_case, ppo_epochs, ...)."""
        ...

    def state_dict(self) -> Optional[dict]: ...

    def load_state_dict(self, state: Optional[dict]) -> None: ...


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


def refuse_request(step_name: str, target: StepTarget) -> None:
    """ValueError when ``target`` carries a variant's request that ``step_name`` does not implement."""
    if target.request is not None:
        raise ValueError(f"{step_name} cannot follow a target with a variant's request "
                         f"({type(target.request).__name__}); the variant's own step does (algos.variants)")
