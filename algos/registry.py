"""The ``--algo`` names and what each one is: a weighting rule, a policy step, what the rule needs estimated.

The training loop (``algos.train``) asks this table for the three parts and names no algorithm
itself. Adding an algorithm is its own module (a rule, a step, or both, behind the seams of
``algos.core``), its settings group in ``algos.config`` if it has settings, and one line of
:data:`ALGORITHMS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from algos.config import ALGORITHMS as ALGORITHM_NAMES
from algos.config import ConfigError, TrainConfig
from algos.core import PolicyStep, RewardOnly, WeightingRule
from algos.cpo import CPOPolicyStep
from algos.crpo import CRPOWeighting
from algos.lagrange import LagrangeWeighting
from algos.networks import Policy
from algos.pdo import PDOWeighting
from algos.pid import PIDWeighting
from algos.ppo import PPOStep
from algos.trpo import TRPOStep
from algos.variants.crpo_projected import ProtectedCRPOWeighting, ProtectedTRPOStep

RuleFactory = Callable[[TrainConfig, Sequence[str], np.ndarray], WeightingRule]
StepFactory = Callable[[TrainConfig, Policy, Sequence[str]], PolicyStep]


@dataclass(frozen=True)
class Algorithm:
    """One ``--algo``: how to build its rule and its step from a run's config."""

    rule: RuleFactory
    """(config, cost_names, cost_limits) -> the weighting rule."""
    step: StepFactory
    """(config, policy, cost_names) -> the policy step."""
    estimate: Callable[[TrainConfig], Optional[str]]
    """What the rule needs estimated from each batch: 'episodes' (J_i = the mean cost of the batch's
    finished episodes, so each sub-env must finish one), 'critic' (the cost critics at the start
    states), or None (the rule reads no estimate)."""


def _trust_region(step_class: type) -> StepFactory:
    def build(config: TrainConfig, policy: Policy, cost_names: Sequence[str]) -> PolicyStep:
        return step_class(policy, config.max_kl, config.cg_iterations, config.cg_damping, config.line_search_steps,
                          config.line_search_backtrack, config.fvp_subsample, config.standardize_cost_advantages)
    return build


def _crpo_variant_active(config: TrainConfig) -> bool:
    """Whether any of CRPO's research options is set (else the paper's rule and step, Algorithm 1)."""
    variant = config.crpo_variant
    return variant.rectification == "projected" or variant.cost_step_correction is not None


def _crpo_rule(config: TrainConfig, cost_names: Sequence[str], limits: np.ndarray) -> WeightingRule:
    rule = CRPOWeighting(cost_names, limits, config.crpo.eta, config.crpo.crpo_rule)
    if not _crpo_variant_active(config):
        return rule
    variant = config.crpo_variant
    return ProtectedCRPOWeighting(rule, variant.rectification, variant.projection_band, variant.projection_slack,
                                  variant.cost_step_correction, variant.projection_min_kept)


def _crpo_step(config: TrainConfig, policy: Policy, cost_names: Sequence[str]) -> PolicyStep:
    return (_trust_region(ProtectedTRPOStep) if _crpo_variant_active(config) else _trust_region(TRPOStep))(
        config, policy, cost_names)


def _pdo_rule(config: TrainConfig, cost_names: Sequence[str], limits: np.ndarray) -> WeightingRule:
    if config.pdo.dual_optimizer == "adam":  # OmniSafe's TRPOLag
        return LagrangeWeighting(cost_names, limits, config.lagrange.lagrange_lr, config.lagrange.lagrange_init)
    return PDOWeighting(cost_names, limits, float(config.pdo.dual_lr))


def _pid_rule(config: TrainConfig, cost_names: Sequence[str], limits: np.ndarray) -> WeightingRule:
    pid = config.pid
    return PIDWeighting(cost_names, limits, pid.pid_kp, pid.pid_ki, pid.pid_kd, pid.pid_delay, pid.pid_p_ema,
                        pid.pid_d_ema, pid.pid_init)


def _lagrange_rule(config: TrainConfig, cost_names: Sequence[str], limits: np.ndarray) -> WeightingRule:
    return LagrangeWeighting(cost_names, limits, config.lagrange.lagrange_lr, config.lagrange.lagrange_init)


def _reward_only(config: TrainConfig, cost_names: Sequence[str], limits: np.ndarray) -> WeightingRule:
    return RewardOnly(len(cost_names))


def _cpo_step(config: TrainConfig, policy: Policy, cost_names: Sequence[str]) -> PolicyStep:
    return CPOPolicyStep(policy, cost_names, config.max_kl, config.cg_iterations, config.cg_damping,
                         config.line_search_steps, config.line_search_backtrack, config.fvp_subsample,
                         config.cpo.cpo_cost_units, config.standardize_cost_advantages)


def _ppo_step(config: TrainConfig, policy: Policy, cost_names: Sequence[str]) -> PolicyStep:
    ppo = config.ppo
    return PPOStep(policy, ppo.ppo_lr, ppo.ppo_clip, ppo.ppo_epochs, ppo.ppo_minibatch, ppo.ppo_target_kl,
                   ppo.ppo_max_grad_norm, config.standardize_cost_advantages)


def _episodes(config: TrainConfig) -> Optional[str]:
    return "episodes"


ALGORITHMS: dict[str, Algorithm] = {
    "crpo": Algorithm(_crpo_rule, _crpo_step, lambda config: config.crpo.crpo_estimate),
    "pdo": Algorithm(_pdo_rule, _trust_region(TRPOStep), _episodes),
    "trpo": Algorithm(_reward_only, _trust_region(TRPOStep), lambda config: None),
    "cpo": Algorithm(_reward_only, _cpo_step, _episodes),  # CPO's step takes the constraints itself
    "ppo-lag": Algorithm(_lagrange_rule, _ppo_step, _episodes),
    "trpo-pid": Algorithm(_pid_rule, _trust_region(TRPOStep), _episodes),
}
assert tuple(ALGORITHMS) == ALGORITHM_NAMES, "algos.config.ALGORITHMS lists the --algo names of this table"


def algorithm(name: str) -> Algorithm:
    """The table's entry for ``name``; ConfigError naming the valid ones."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ConfigError(f"unknown algo {name!r}; expected one of {', '.join(ALGORITHMS)}") from None
