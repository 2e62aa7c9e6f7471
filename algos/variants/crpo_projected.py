"""CRPO's research variants (this suite's, not the paper's), composed onto the paper's rule and step.

Algorithm 1 (``algos.crpo``) takes a plain TRPO step on the reward or on one violated cost. The
variants here ask more of that step, and exist because plain CRPO can lower an episode's cost by
ending the episode sooner (``docs/crpo_cartpole.md``, ``docs/crpo_projected.md``):

- ``rectification="projected"``: no step may make worse, to first order, what the other steps are
  there to protect. A cost step keeps only the part of its natural direction that neither lowers the
  reward nor raises another cost near its limit (J_j > d_j - b, the band b = eta unless
  ``projection_band`` sets it); a reward step (taken while every J_i <= d_i + eta) does not raise a
  cost near its limit. The projection is in the Fisher metric (:func:`project_onto_cone`).
- ``projection_slack`` s > 0: a protected cost below its limit may rise by s (d_j - J_j) to first
  order; the step is then CPO's linearised problem with those constraints (:func:`slack_step`).
- ``projection_min_kept``: a projected direction that keeps less than this share of the natural
  direction's Fisher length is dropped for the plain one.
- ``cost_step_correction`` k: a cost step lowers J_i by at most k (J_i - d_i) to first order
  (plain or projected CRPO).

:class:`ProtectedCRPOWeighting` wraps the paper's :class:`algos.crpo.CRPOWeighting` (its choice, its
N_0 and w_out, its draws, unchanged) and attaches a :class:`Protection` to each target;
:class:`ProtectedTRPOStep` follows it on :class:`algos.trpo.TrustRegionProblem`. With none of the
options set, ``algos.registry`` uses the paper's rule and step instead.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np
import torch

from algos.core import PolicyBatch, StepContext, StepInfo, StepTarget
from algos.cpo import solve_cpo_step
from algos.crpo import CRPOWeighting
from algos.networks import Policy
from algos.trpo import TRPOStep, TrustRegionProblem
from algos.trust_region import MatVec, conjugate_gradient


class Protection(NamedTuple):
    """What a variant's target asks of :class:`ProtectedTRPOStep` (``StepTarget.request``)."""

    preserve_reward: bool = False
    """The step must not lower the reward to first order (a projected cost step)."""
    preserve_costs: tuple[int, ...] = ()
    """Costs (0-based, in cost_names order) the step must not raise to first order: those within the
    band of their limits or above, the stepped cost excepted."""
    min_kept: float = 0.0
    """When the projected direction d keeps less than this share of x's Fisher length,
    sqrt(d.Fd / x.Fx), the step takes x unprojected."""
    cost_slack: tuple[float, ...] = ()
    """How far (>= 0, in the units of J_i) each of ``preserve_costs`` may rise to first order; empty = 0
    each, the cone. With a positive slack the step is CPO's linearised problem instead of the projection."""
    correction: Optional[tuple[int, float]] = None
    """(i, m), for a step that descends cost i (weights -e_i): the step is shortened so that J_i falls by
    at most m to first order (units of J_i); None = the whole trust region."""


def cost_surrogate_units(advantages: np.ndarray, episodes: int, standardized: bool) -> np.ndarray:
    """(p,) how much J_i (the mean undiscounted cost per finished episode) changes, to first order, per
    unit change of cost i's surrogate mean_j [ratio_j A_ij] on the batch's ``advantages`` (B, 1 + p).

    An episode's cost is the sum of its steps' costs, so the per-sample surrogate times the samples per
    finished episode is the episode cost's (CPO's ``cpo_cost_units="episode"``); a standardised column
    A / std(A) (its centring has zero expected gradient) adds its std.
    """
    scale = np.full(advantages.shape[1] - 1, advantages.shape[0] / max(episodes, 1), dtype=np.float64)
    if standardized:
        std = advantages[:, 1:].std(0)
        scale *= np.where(std > 1e-8, std, 1.0)
    return scale


class ProtectedCRPOWeighting:
    """Algorithm 1's rule, each target carrying the variant's :class:`Protection`."""

    def __init__(self, crpo: CRPOWeighting, rectification: str = "plain", band: Optional[float] = None,
                 slack: float = 0.0, correction: Optional[float] = None, min_kept: float = 0.0):
        self.crpo = crpo
        self.projected = rectification == "projected"
        self.band = crpo.eta if band is None else band
        self.slack = slack
        self.correction = correction
        self.min_kept = min_kept

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        target = self.crpo.target(estimates, rng)
        violated = self.crpo.last_violated
        limits = self.crpo.cost_limits
        # The protected costs: those within the band of their limits or above, the target excepted
        # (docs/crpo_projected.md: protecting only those above d_i lets a reward step or another cost's
        # step push them over, and the next step must undo it).
        near = np.flatnonzero(np.asarray(estimates) > limits - self.band)
        over = tuple(int(i) for i in near if i != violated) if self.projected else ()
        # projection_slack s: a protected cost below its limit may rise by s (d_j - J_j) to first order.
        room = tuple(self.slack * max(0.0, float(limits[j] - estimates[j])) for j in over) if self.slack > 0 else ()
        correction = None
        if violated is not None and self.correction is not None:
            # cost_step_correction k: lower J_i by at most k (J_i - d_i) to first order.
            correction = (int(violated), self.correction * float(estimates[violated] - limits[violated]))
        protection = Protection(preserve_reward=self.projected and violated is not None, preserve_costs=over,
                                min_kept=self.min_kept, cost_slack=room, correction=correction)
        return target._replace(request=protection)

    def columns(self) -> dict[str, float | str]:
        return self.crpo.columns()

    def state_dict(self) -> dict:
        return self.crpo.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.crpo.load_state_dict(state)


def project_onto_cone(direction: torch.Tensor, gradients: list[torch.Tensor], fvp: MatVec,
                      cg_iterations: int) -> tuple[torch.Tensor, bool]:
    """The Fisher-metric projection of ``direction`` x onto the cone {d : h_k . d >= 0 for every k}.

    minimise (d - x)^T F (d - x) / 2  subject to  h_k . d >= 0  (``gradients`` are the h_k)

    Its solution is d = x + sum_k mu_k F^-1 h_k with mu >= 0 (KKT); with M_kl = h_k . F^-1 h_l the
    multipliers of the active constraints solve M_AA mu_A = -(h . x)_A. With m constraints (1 + the
    number of costs at most) every active set is tried and the feasible one closest to x is kept.
    For one constraint this is x - (h . x / h . F^-1 h) F^-1 h when h . x < 0, else x. Returns the
    direction and whether it changed.
    """
    changes = np.array([float(h @ direction) for h in gradients])
    if (changes >= 0).all():
        return direction, False
    natural = [conjugate_gradient(fvp, h, cg_iterations) for h in gradients]  # F^-1 h_k
    m = len(gradients)
    gram = np.array([[float(gradients[k] @ natural[j]) for j in range(m)] for k in range(m)])
    tolerance = 1e-9 * np.abs(changes).max()
    best: Optional[tuple[float, np.ndarray]] = None
    for mask in range(1, 2**m):
        active = [k for k in range(m) if mask >> k & 1]
        multipliers = np.zeros(m)
        try:
            multipliers[active] = np.linalg.solve(gram[np.ix_(active, active)], -changes[active])
        except np.linalg.LinAlgError:
            continue
        if (multipliers < 0).any() or (changes + gram @ multipliers < -tolerance).any():
            continue
        distance = float(multipliers @ gram @ multipliers)  # (d - x)^T F (d - x)
        if best is None or distance < best[0]:
            best = (distance, multipliers)
    if best is None:  # the cone has no point besides 0 that the solve could find: take no step
        return torch.zeros_like(direction), True
    for k in range(m):
        if best[1][k] > 0:
            direction = direction + float(best[1][k]) * natural[k]
    return direction, True


def slack_step(gradient: torch.Tensor, protected_gradients: list[torch.Tensor], allowances: list[float],
               fvp: MatVec, max_kl: float, cg_iterations: int) -> tuple[torch.Tensor, bool]:
    """The step of CPO's linearised problem with the protections as its constraints.

    maximise g . x  subject to  h_k . x >= -allowance_k  and  0.5 x^T F x <= max_kl

    (:func:`algos.cpo.solve_cpo_step` with B = -h, c = -allowance <= 0, so x = 0 is feasible and no
    recovery arises). With every allowance 0 this is the cone projection of :func:`project_onto_cone`
    scaled to the trust region; a positive allowance lets the step use that much of the protected
    signal's room. Returns the step (on the trust region's boundary unless g is flat there) and
    whether a constraint binds.
    """
    dtype = gradient.dtype

    def hvp(v: np.ndarray) -> np.ndarray:
        return fvp(torch.from_numpy(v).to(dtype)).double().numpy()

    rows = -torch.stack(protected_gradients).double().numpy()
    solution = solve_cpo_step(gradient.double().numpy(), rows, -np.asarray(allowances, dtype=np.float64),
                              hvp, max_kl, cg_iterations)
    return torch.from_numpy(solution.step).to(dtype), solution.case != "unconstrained"




def protected_trpo_step(policy: Policy, batch: PolicyBatch, target: StepTarget, max_kl: float,
                        cg_iterations: int, cg_damping: float, line_search_steps: int,
                        line_search_backtrack: float, fvp_subsample: int = 1,
                        cost_units: Optional[np.ndarray] = None) -> StepInfo:
    """The TRPO step of ``target`` with its :class:`Protection` (``target.request``; None = the plain step).

    With ``preserve_reward`` / ``preserve_costs`` the natural direction x is first projected, in the
    same (damped) Fisher metric, onto the directions that do not lower the reward / raise those costs
    to first order (:func:`project_onto_cone`); the projected direction d still ascends the target
    (g . d = d^T F d >= 0) and is scaled to the trust region like any other. With a positive
    ``cost_slack`` the protections become CPO's linearised constraints instead (:func:`slack_step`).
    ``cost_units`` (p,) converts J units to surrogate units (:func:`cost_surrogate_units`); needed
    for a slack or a correction.
    """
    protection = target.request if target.request is not None else Protection()
    if not isinstance(protection, Protection):
        raise ValueError(f"protected_trpo_step follows a Protection request, got {type(protection).__name__}")
    protected = protection.preserve_reward or bool(protection.preserve_costs)
    problem = TrustRegionProblem(policy, batch, target.weights, cg_damping, fvp_subsample, keep_graph=protected)
    gradient, fvp = problem.gradient, problem.fvp
    # The gradients of the signals this step must not worsen: +A_0 for the reward, -A_i for cost i.
    signals = ([(0, 1.0)] if protection.preserve_reward else []) + [(1 + i, -1.0) for i in protection.preserve_costs]
    protected_gradients = [problem.signal_gradient(k, sign) for k, sign in signals]

    projected = False
    x_fx: Optional[float] = None  # x^T F x of the step's direction, when the projection check computed it
    if protected and any(slack > 0 for slack in protection.cost_slack):
        if cost_units is None:
            raise ValueError("protected_trpo_step: a target with cost_slack needs cost_units")
        # h_k . x >= -allowance_k, in surrogate units: 0 for the reward, slack_i / units_i for cost i.
        allowances = [0.0] * protection.preserve_reward + [
            slack / float(cost_units[i]) for i, slack in zip(protection.preserve_costs, protection.cost_slack)]
        step, projected = slack_step(gradient, protected_gradients, allowances, fvp, max_kl, cg_iterations)
        # The solver's step is the trust region's already (scale 1 below); a zero step is no step.
        direction, x_fx = step, (2.0 * max_kl if bool(step.abs().max() > 0) else 0.0)
    else:
        direction = conjugate_gradient(fvp, gradient, cg_iterations)  # x = F^-1 g
        if protected:
            kept_direction, projected = project_onto_cone(direction, protected_gradients, fvp, cg_iterations)
            if projected and protection.min_kept > 0.0:
                d_fd, plain_fx = float(kept_direction @ fvp(kept_direction)), float(direction @ fvp(direction))
                projected = math.sqrt(max(d_fd, 0.0) / max(plain_fx, 1e-300)) >= protection.min_kept
                x_fx = d_fd if projected else plain_fx
            if projected:
                direction = kept_direction

    full_step = problem.full_step(direction, max_kl, x_fx)
    if full_step is not None and protection.correction is not None:
        if cost_units is None:
            raise ValueError("protected_trpo_step: a target with a correction needs cost_units")
        cost, most = protection.correction
        if not np.array_equal(target.weights, -np.eye(len(target.weights))[1 + cost]):
            raise ValueError(f"protected_trpo_step: a correction of cost {cost} needs a step that descends it alone, "
                             f"weights -e_{cost + 1}; got {target.weights}")
        # J_cost's first-order fall along the step: the rise of the step's own surrogate (of -A_cost), in J units.
        fall = float(cost_units[cost]) * float(gradient @ full_step)
        if fall > most:
            full_step = (max(most, 0.0) / fall) * full_step
    return problem.line_search(full_step, max_kl, line_search_steps, line_search_backtrack, projected)


class ProtectedTRPOStep(TRPOStep):
    """:func:`protected_trpo_step` as a :class:`algos.core.PolicyStep` (CRPO's variants): the TRPO step's
    settings and state, another direction."""

    def step(self, batch: PolicyBatch, target: StepTarget, context: StepContext) -> StepInfo:
        protection = target.request
        budgets = protection is not None and (bool(protection.cost_slack) or protection.correction is not None)
        # J_i per unit of cost i's surrogate, for a step that budgets J_i (projection_slack, cost_step_correction).
        cost_units = cost_surrogate_units(context.raw_advantages, context.episodes,
                                          self.standardizes_cost_advantages) if budgets else None
        return protected_trpo_step(self.policy, batch, target, self.max_kl, self.cg_iterations, self.cg_damping,
                                   self.line_search_steps, self.line_search_backtrack, self.fvp_subsample,
                                   cost_units)
