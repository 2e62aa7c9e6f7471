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

from algos.cpo import solve_cpo_step
from algos.networks import CriticEnsemble, EnsembleRegression, Policy, flat_parameters, set_flat_parameters
from algos.trust_region import MatVec, backtracking_line_search, conjugate_gradient, fisher_vector_product, flat_grad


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
    """The step must not lower the reward to first order: the natural direction is projected, in the
    Fisher metric, onto the half-space where it does not (CRPO rectification='projected', this
    suite's variant, not the paper's)."""
    preserve_costs: tuple[int, ...] = ()
    """Costs (0-based, in cost_names order) the step must not raise to first order, by the same
    projection (CRPO rectification='projected': the costs within eta of their limits or above)."""
    min_kept: float = 0.0
    """When the projected direction d keeps less than this share of x's Fisher length,
    sqrt(d.Fd / x.Fx), the step takes x unprojected (CRPO projection_min_kept)."""
    cost_slack: tuple[float, ...] = ()
    """How far (>= 0, in the units of J_i) each of ``preserve_costs`` may rise to first order; empty = 0
    each, the cone. With a positive slack the step is CPO's linearised problem instead of the
    projection (CRPO projection_slack; :func:`trpo_step`)."""
    correction: Optional[tuple[int, float]] = None
    """(i, m), for a step that descends cost i (weights -e_i): the step is shortened so that J_i falls by
    at most m to first order (units of J_i, via ``trpo_step``'s ``cost_units``), CRPO
    cost_step_correction; None = the whole trust region."""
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
    """Whether the projection of ``preserve_reward`` / ``preserve_costs`` changed the direction."""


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


def trpo_step(policy: Policy, batch: PolicyBatch, target: StepTarget, max_kl: float,
              cg_iterations: int, cg_damping: float, line_search_steps: int,
              line_search_backtrack: float, fvp_subsample: int = 1,
              cost_units: Optional[np.ndarray] = None) -> StepInfo:
    """One trust-region step of ``policy`` towards the advantage ``batch.advantages @ target.weights``.

    maximise   L(w) = mean_j [pi_w(a_j|s_j) / pi_old(a_j|s_j) * A_j]
    subject to mean_j KL(pi_old(.|s_j) || pi_w(.|s_j)) <= max_kl

    The Fisher matrix of CG and of the step size is estimated on every ``fvp_subsample``-th sample
    (an unbiased estimate of the same mean); the gradient and the line search's KL use them all.

    With ``target.preserve_reward`` / ``preserve_costs`` the natural direction x is first projected,
    in the same (damped) Fisher metric, onto the directions that do not lower the reward / raise those
    costs to first order (:func:`project_onto_cone`); the projected direction d still ascends the
    target (g . d = d^T F d >= 0) and is scaled to the trust region like any other.

    With a positive ``target.cost_slack`` the protections become CPO's linearised constraints instead
    (:func:`slack_step`): a protected cost may rise by its slack to first order, the reward still not
    fall. ``cost_units`` (p,) then converts: cost i's surrogate changes by 1 when J_i changes by
    ``cost_units[i]`` (the training loop's :func:`cost_surrogate_units`).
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
    protected = target.preserve_reward or bool(target.preserve_costs)
    gradient = flat_grad(surrogate, params, retain_graph=protected)
    fvp_obs, fvp_old_params = obs[::fvp_subsample], old_params[::fvp_subsample]
    fvp = fisher_vector_product(lambda: policy.kl(fvp_obs, fvp_old_params), params, cg_damping)
    # The gradients of the signals this step must not worsen: +A_0 for the reward, -A_i for cost i.
    signals = ([(0, 1.0)] if target.preserve_reward else []) + [(1 + i, -1.0) for i in target.preserve_costs]
    protected_gradients = [flat_grad(surrogate_of(log_prob, sign * batch.advantages[:, k]), params,
                                     retain_graph=True) for k, sign in signals]

    projected = False
    x_fx: Optional[float] = None  # x^T F x of the step's direction, when the projection check computed it
    if protected and any(slack > 0 for slack in target.cost_slack):
        if cost_units is None:
            raise ValueError("trpo_step: a target with cost_slack needs cost_units")
        # h_k . x >= -allowance_k, in surrogate units: 0 for the reward, slack_i / units_i for cost i.
        allowances = [0.0] * target.preserve_reward + [
            slack / float(cost_units[i]) for i, slack in zip(target.preserve_costs, target.cost_slack)]
        step, projected = slack_step(gradient, protected_gradients, allowances, fvp, max_kl, cg_iterations)
        # The solver's step is the trust region's already (scale 1 below); a zero step is no step.
        direction, x_fx = step, (2.0 * max_kl if bool(step.abs().max() > 0) else 0.0)
    else:
        direction = conjugate_gradient(fvp, gradient, cg_iterations)  # x = F^-1 g
        if protected:
            kept_direction, projected = project_onto_cone(direction, protected_gradients, fvp, cg_iterations)
            if projected and target.min_kept > 0.0:
                d_fd, plain_fx = float(kept_direction @ fvp(kept_direction)), float(direction @ fvp(direction))
                projected = math.sqrt(max(d_fd, 0.0) / max(plain_fx, 1e-300)) >= target.min_kept
                x_fx = d_fd if projected else plain_fx
            if projected:
                direction = kept_direction

    surrogate_before = float(surrogate.detach())
    if x_fx is None:
        x_fx = float(direction @ fvp(direction))
    if not (math.isfinite(x_fx) and x_fx > 0):
        return StepInfo(surrogate_before, 0.0, 0.0, 0.0, projected)
    full_step = math.sqrt(2.0 * max_kl / x_fx) * direction  # step size sqrt(2 delta / x^T F x)
    if target.correction is not None:
        if cost_units is None:
            raise ValueError("trpo_step: a target with a correction needs cost_units")
        cost, most = target.correction
        if not np.array_equal(target.weights, -np.eye(len(target.weights))[1 + cost]):
            raise ValueError(f"trpo_step: a correction of cost {cost} needs a step that descends it alone, "
                             f"weights -e_{cost + 1}; got {target.weights}")
        # J_cost's first-order fall along the step: the rise of the step's own surrogate (of -A_cost), in J units.
        fall = float(cost_units[cost]) * float(gradient @ full_step)
        if fall > most:
            full_step = (max(most, 0.0) / fall) * full_step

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


class FlatAdam:
    """``torch.optim.Adam``'s update, op for op as its default (single-tensor) CPU path, on one flat tensor.

    Why: the default Adam loops over the 2 x layers parameter tensors with ~7 small ops each; on the
    critics' ~10,000 parameters (SafeHopperVelocity-v0) ``optimizer.step()`` took 260-390 us, the same
    ops on one flat tensor 33-40 us (one thread, loaded machine). ``torch._fused_adam_`` on the flat
    tensor would be ~12 us, but it is private and rounds differently (``Adam(fused=True)``: 3.7e-7 in
    the parameters after one iteration); this update gives exactly torch's default Adam's float32
    numbers on the same gradients. Only plain Adam: no weight decay, amsgrad or maximize.
    """

    def __init__(self, parameters: torch.Tensor, gradient: torch.Tensor, exp_avg: torch.Tensor,
                 exp_avg_sq: torch.Tensor, step: float, lr: float, betas: tuple[float, float], eps: float):
        self.parameters, self.gradient = parameters, gradient
        self.exp_avg, self.exp_avg_sq = exp_avg, exp_avg_sq
        self.step_count = float(step)
        """Steps taken so far (torch keeps it as a float32 tensor; exact up to 2^24 steps)."""
        self.lr, (self.beta1, self.beta2), self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        # Python-float operands become a tensor on every call; 0-dim tensors of the parameters' dtype
        # are the same numbers (torch rounds the scalar to that dtype too) without that cost.
        scalar = dict(dtype=parameters.dtype, device=parameters.device)
        self._beta2 = torch.tensor(self.beta2, **scalar)
        self._eps = torch.tensor(self.eps, **scalar)
        self._bias_correction2_sqrt = torch.tensor(1.0, **scalar)
        self._denom = torch.empty_like(parameters)

    def step(self) -> None:
        """One Adam step of :attr:`parameters` along :attr:`gradient` (Kingma & Ba 2015, Algorithm 1)."""
        self.step_count += 1
        self.exp_avg.lerp_(self.gradient, 1 - self.beta1)
        self.exp_avg_sq.mul_(self._beta2).addcmul_(self.gradient, self.gradient, value=1 - self.beta2)
        bias_correction1 = 1 - self.beta1 ** self.step_count
        bias_correction2 = 1 - self.beta2 ** self.step_count
        self._bias_correction2_sqrt.fill_(bias_correction2 ** 0.5)
        torch.sqrt(self.exp_avg_sq, out=self._denom)
        self._denom.div_(self._bias_correction2_sqrt).add_(self._eps)
        self.parameters.addcdiv_(self.exp_avg, self._denom, value=-self.lr / bias_correction1)


def _adam_settings(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                   caller: str = "fit_critics") -> dict:
    """lr, betas and eps of a plain Adam over exactly ``parameters``; ValueError for anything else."""
    groups = optimizer.param_groups
    if not isinstance(optimizer, torch.optim.Adam) or len(groups) != 1 \
            or [id(p) for p in groups[0]["params"]] != [id(p) for p in parameters]:
        raise ValueError(f"{caller} needs torch.optim.Adam(module.parameters(), lr=...), one group over the "
                         f"module's parameters in order; got {type(optimizer).__name__} with {len(groups)} group(s)")
    group = groups[0]
    unsupported = [name for name in ("weight_decay", "amsgrad", "maximize", "differentiable") if group.get(name)]
    if unsupported:
        raise ValueError(f"{caller} implements plain Adam; the optimizer sets {', '.join(unsupported)}: "
                         f"build it as torch.optim.Adam(module.parameters(), lr=...)")
    lr, (beta1, beta2) = group["lr"], group["betas"]
    return {"lr": float(lr), "betas": (float(beta1), float(beta2)), "eps": float(group["eps"])}


def fit_critics(critics: CriticEnsemble, optimizer: torch.optim.Optimizer,
                observations: torch.Tensor, targets: torch.Tensor, epochs: int, minibatch: int,
                generator: torch.Generator) -> float:
    """Regress every critic on its targets, (B, K), with a few epochs of shuffled minibatches.

    ``optimizer`` is a ``torch.optim.Adam`` over ``critics.parameters()``: it keeps the moments and
    the step count (what checkpoints save and restore), and its lr, betas and eps are used; the
    step itself is :class:`FlatAdam` on the gradient of :class:`EnsembleRegression`, the hand-written
    forward and backward (see there for why). The result is autograd + ``optimizer.step()``'s up to
    float32 rounding: the same minibatches (one ``randperm`` of ``generator`` an epoch, the last
    minibatch short), the same loss (the sum over critics of each critic's MSE: the critics share no
    parameter, so this trains each on its own loss), the same Adam.

    Seconds per fit, one torch thread, median of 7 rounds, reference and new alternating on a shared
    2-core machine (``python tests/test_networks_fit.py 7``; the reference is the autograd +
    ``optimizer.step()`` fit this replaced), wall and CPU time agreeing:
    SafeHopperVelocity-v0 (obs 11, 2 critics, (64, 64), 20,000 samples, 10 epochs of 128):
    1.58 -> 0.29 s (5.5x; 0.18 ms a minibatch step); CartPole (obs 4, 3 critics, (128, 128), 4,000
    samples, 5 epochs of 512): 0.156 -> 0.101 s (1.5x); Acrobot (obs 6, same): 0.168 -> 0.102 s
    (1.6x). At (128, 128) and 512 samples a step is mostly the three (128 x 129) x (129 x 512)
    batched products, which autograd runs too. Parameters after one fit differ from the reference's
    by at most 4.2e-7 (Hopper) and 1.2e-7 (CartPole, Acrobot): the gradient's float32 rounding.

    Returns the mean squared error per critic over the batch before fitting (summed over critics).
    """
    parameters = list(critics.parameters())
    _adam_settings(optimizer, parameters)  # refuse an optimizer this does not implement before any work
    num_samples = observations.shape[0]
    if targets.shape != (num_samples, critics.num_critics):
        raise ValueError(f"targets must be (samples, critics) = ({num_samples}, {critics.num_critics}), "
                         f"got {tuple(targets.shape)}")
    with torch.no_grad():
        loss_before = float((critics(observations) - targets).pow(2).mean(0).sum())
    if epochs < 1 or num_samples == 0:
        return loss_before  # no step: the optimizer's state stays as it is, as torch's would

    regression = EnsembleRegression(critics, observations, targets)
    adam = flat_adam_from(optimizer, parameters, regression)
    for _ in range(epochs):
        order = torch.randperm(num_samples, generator=generator)
        regression.shuffle(order)
        for start in range(0, num_samples, minibatch):
            regression.minibatch_gradient(start, min(start + minibatch, num_samples))
            adam.step()
    regression.write_parameters()
    write_adam_state(optimizer, parameters, regression, adam)
    return loss_before


def flat_adam_from(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                   regression, caller: str = "fit_critics") -> FlatAdam:
    """A FlatAdam on ``regression``'s flat ``parameters`` and ``gradient`` that starts from ``optimizer``'s
    state and settings (``regression``: an :class:`EnsembleRegression` or ``ppo.SurrogateGradient``)."""
    settings = _adam_settings(optimizer, parameters, caller)
    states = [optimizer.state[p] for p in parameters]
    steps = {float(state["step"]) if state else 0.0 for state in states}
    if len(steps) != 1:
        raise ValueError(f"the optimizer's parameters are at different Adam steps {sorted(steps)}; "
                         f"{caller} expects one step count for all (a fresh or checkpointed Adam)")
    moments = [regression.flatten([state[key] if state else torch.zeros_like(p) for state, p in zip(states, parameters)])
               for key in ("exp_avg", "exp_avg_sq")]
    return FlatAdam(regression.parameters, regression.gradient, *moments, steps.pop(), **settings)


def write_adam_state(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                     regression, adam: FlatAdam) -> None:
    """``adam``'s moments and step back into ``optimizer``, as torch.optim.Adam keeps them (a float32 step)."""
    for p, exp_avg, exp_avg_sq in zip(parameters, regression.unflatten(adam.exp_avg), regression.unflatten(adam.exp_avg_sq)):
        state = optimizer.state[p]
        if state:  # in place, as torch's own step updates them
            state["step"].fill_(adam.step_count)
            state["exp_avg"].copy_(exp_avg)
            state["exp_avg_sq"].copy_(exp_avg_sq)
        else:
            step_dtype = torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
            optimizer.state[p] = {"step": torch.tensor(adam.step_count, dtype=step_dtype), "exp_avg": exp_avg,
                                  "exp_avg_sq": exp_avg_sq}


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
