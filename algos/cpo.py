"""CPO's step: Achiam, Held, Tamar & Abbeel (ICML 2017), "Constrained Policy Optimization".

Each iteration linearises the reward surrogate (gradient g) and the p cost surrogates (gradients B_i,
values c_i = J_i - d_i) around the current policy and takes the step (paper, Section 6.1)

    maximise   g.x
    subject to c_i + B_i.x <= 0   (i = 1..p)   and   0.5 x.H x <= delta        (H: the Fisher)

or, when no x satisfies both constraints, the recovery step that lowers the worst linearised
violation as far as the trust region allows, argmin_{0.5 x.H x <= delta} max_i (c_i + B_i.x)
(for p = 1 this is the paper's -sqrt(2 delta / b.H^-1 b) H^-1 b).

:func:`solve_cpo_step` is that small convex problem, pure numpy. :func:`cpo_step` wraps it for a
policy and a batch, with the paper's backtracking line search (the KL bound and the cost surrogates'
allowances are checked on the real surrogates), as :func:`algos.trpo.trpo_step` does for TRPO.

How it is solved. The maximiser lies in the span of H^-1 g and the H^-1 B_i (stationarity:
lambda H x = g - B^T nu), so after p + 1 conjugate-gradient solves everything is a problem in at most
p + 1 dimensions, described by q = g.H^-1 g, r = B H^-1 g (p,) and S = B H^-1 B^T (p, p).

- p = 1: the closed form of the paper's Appendix 10.2, rewritten for the maximisation above.
  The appendix states the problem as a minimisation, min g~.x with g~ = -g, so its r is
  g~.H^-1 b = -r here; written in our r, nu*(lambda) = (lambda c + r)_+ / s and
  Lambda_a = {lambda >= 0: lambda c + r > 0}, Lambda_b = {lambda >= 0: lambda c + r <= 0}
  (OmniSafe's cpo.py uses the ascent gradient's r in the appendix's formula, which flips this sign).
  With A = q - r^2 / s and B = 2 delta - c^2 / s (our trust region is 0.5 x.H x <= delta),
  f_a(lambda) = -(A / lambda + B lambda) / 2 + r c / s and f_b(lambda) = -(q / lambda + 2 delta lambda) / 2;
  lambda* is the better of Proj(sqrt(A / B), Lambda_a) and Proj(sqrt(q / (2 delta)), Lambda_b), and
  x* = (H^-1 g - nu* H^-1 b) / lambda*. Degenerate inputs (g = 0, b = 0, g parallel to b in the
  H^-1 metric, the constraint tangent to the trust region) go to the general solver below.
- p > 1 (and the degenerate p = 1 cases): exact, by enumerating active sets. The Gram matrix
  G = [[q, r^T], [r, S]] of the span is factorised G = U^T U (eigendecomposition, numerically zero
  directions dropped); in the coordinates z = U a of a step x = H^-1 [g, B^T] a the trust region is
  the ball |z|^2 <= 2 delta, the objective u_0.z and the constraints c_i + u_i.z <= 0, with u_k the
  columns of U. The dual of this ball-constrained LP is min_{nu >= 0} sqrt(2 delta) |u_0 - W^T nu| - c.nu
  (W the rows u_i; the paper's max_{lambda, nu} -(q - 2 r.nu + nu.S nu) / (2 lambda) + c.nu - lambda delta
  with lambda eliminated). Every KKT point solves, for its active set A, "maximise u_0.z over the
  affine set W_A z = -c_A within the ball", whose solution is closed form: z = v + rho u_perp / |u_perp|
  with v the minimum-norm point of the affine set, rho = sqrt(2 delta - |v|^2) and u_perp the part of
  u_0 orthogonal to the rows of W_A (or z = v when u_perp = 0: the objective is flat there). So the
  solver builds these candidates for all 2^p sets A, keeps the feasible ones and returns the best
  (ties, which only arise when the maximiser is not unique, go to the smallest step). The optimum is
  always among the candidates, so the result is exact up to rounding; p <= 5 costs a few
  milliseconds. The recovery problem min_{|z|^2 <= 2 delta} max_i (c_i + u_i.z) is solved the same
  way (its value decides feasibility exactly: feasible iff it is <= 0 up to rounding): for each set A
  of constraints at the maximum, minimise u_a.z over the affine set where they are equal.
  With cg_iterations >= n the CG solves, and hence the step, are exact up to rounding.
"""

from __future__ import annotations

import itertools
import math
from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np
import torch

from algos.core import PolicyBatch, StepContext, StepTarget, refuse_request
from algos.networks import Policy, flat_parameters, set_flat_parameters
from algos.trust_region import conjugate_gradient, fisher_vector_product, flat_grad

HessianVectorProduct = Callable[[np.ndarray], np.ndarray]

_RANK_TOL = 1e-12  # relative size below which an eigenvalue / singular value counts as zero
_FEASIBILITY_TOL = 1e-10  # relative to |c| + sqrt(2 delta) max_i |B_i|_{H^-1}
_TIE_TOL = 1e-12  # relative to sqrt(2 delta) |g|_{H^-1}


class CPOStep(NamedTuple):
    """The solution of CPO's linearised step problem and its dual variables."""

    step: np.ndarray
    """(n,) the step x."""
    recovery: bool
    """True when no x satisfies both the trust region and c + B x <= 0: the recovery step was taken."""
    case: str
    """'unconstrained' (no cost constraint binds: the TRPO step), 'constrained' (some c_i + B_i.x = 0
    binds) or 'recovery'."""
    trust_multiplier: float
    """lambda*, the trust region's multiplier: x = (H^-1 g - H^-1 B^T nu*) / lambda* (0 in recovery,
    and when the trust region does not bind)."""
    cost_multipliers: np.ndarray
    """(p,) nu*, the cost constraints' multipliers. In recovery x = -H^-1 B^T nu* (p = 1: nu* =
    sqrt(2 delta / b.H^-1 b), the paper's recovery step)."""
    predicted_improvement: float
    """g.x, the reward surrogate's linear change."""
    predicted_costs: np.ndarray
    """(p,) c + B x, the linearised constraint values after the step (<= 0 unless recovery)."""
    predicted_kl: float
    """0.5 x.H x (from the CG solves; = max_kl when the trust region binds)."""


def _inverse_hessian_times(hvp: HessianVectorProduct, b: np.ndarray, iterations: int) -> np.ndarray:
    """H^-1 b by the suite's conjugate gradient, stopping once the residual is 1e-12 of |b|."""

    def matvec(v: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(np.asarray(hvp(v.numpy().copy()), dtype=np.float64))

    b_t = torch.from_numpy(np.ascontiguousarray(b, dtype=np.float64))
    return conjugate_gradient(matvec, b_t, iterations, residual_tol=1e-24 * float(b @ b)).numpy()


def solve_cpo_step(g: np.ndarray, B: np.ndarray, c: np.ndarray, hvp: HessianVectorProduct,
                   max_kl: float, cg_iterations: int = 10) -> CPOStep:
    """CPO's step: argmax g.x s.t. 0.5 x.H x <= max_kl and c + B x <= 0, else the recovery step.

    g (n,) is the reward surrogate's gradient, B (p, n) the cost surrogates' gradients (one row per
    constraint), c (p,) the values J_i - d_i, ``hvp(v) = H v`` with H symmetric positive definite.
    The module docstring says how the problem is solved (closed form for p = 1, exact active-set
    enumeration of the (p + 1)-dimensional problem otherwise). When the maximiser is not unique
    (g = 0, or g a combination of binding constraint rows) the smallest such step is returned.
    """
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    n = g.shape[0]
    B = np.asarray(B, dtype=np.float64)
    B = B.reshape(1, n) if B.ndim == 1 else B
    c = np.atleast_1d(np.asarray(c, dtype=np.float64))
    if B.ndim != 2 or B.shape[1] != n or c.shape != (B.shape[0],):
        raise ValueError(f"solve_cpo_step expects g (n,), B (p, n) and c (p,); got g {g.shape}, "
                         f"B {B.shape}, c {c.shape}")
    if not (math.isfinite(max_kl) and max_kl > 0):
        raise ValueError(f"max_kl must be a positive number, got {max_kl!r}")
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(B)) and np.all(np.isfinite(c))):
        raise ValueError("solve_cpo_step got a non-finite gradient or constraint value")
    p = B.shape[0]

    h_inv_g = _inverse_hessian_times(hvp, g, cg_iterations)
    h_inv_b = np.zeros((n, p))
    for i in range(p):
        h_inv_b[:, i] = _inverse_hessian_times(hvp, B[i], cg_iterations)
    q = float(g @ h_inv_g)
    r = B @ h_inv_g
    S = B @ h_inv_b
    S = 0.5 * (S + S.T)

    solution = _single_constraint(q, float(r[0]), float(S[0, 0]), float(c[0]), max_kl) if p == 1 else None
    if solution is None:
        solution = _solve_in_span(q, r, S, c, max_kl)
    coefficients, recovery, case, trust_multiplier, cost_multipliers = solution
    step = coefficients[0] * h_inv_g + h_inv_b @ coefficients[1:]
    gram = np.block([[np.array([[q]]), r[None, :]], [r[:, None], S]])
    return CPOStep(step, recovery, case, float(trust_multiplier), np.asarray(cost_multipliers, dtype=np.float64),
                   float(g @ step), c + B @ step, float(0.5 * coefficients @ gram @ coefficients))


# --- p = 1: the paper's closed form (Appendix 10.2) ------------------------------------------------------

_Solution = tuple[np.ndarray, bool, str, float, np.ndarray]


def _single_constraint(q: float, r: float, s: float, c: float, max_kl: float) -> Optional[_Solution]:
    """Closed form for one constraint; None for the degenerate inputs the general solver handles.

    Coefficients a of x = a_0 H^-1 g + a_1 H^-1 b. See the module docstring for the notation.
    """
    if not (q > 0 and s > 0):
        return None
    two_delta = 2.0 * max_kl
    b_coef = two_delta - c * c / s  # the paper's B: > 0 iff the plane c + b.x = 0 cuts the trust region
    if b_coef < 0 and c > 0:  # the whole trust region is infeasible: recovery
        nu = math.sqrt(two_delta / s)
        return np.array([0.0, -nu]), True, "recovery", 0.0, np.array([nu])
    if b_coef < 0:  # c < 0: the whole trust region is feasible: the TRPO step
        lam = math.sqrt(q / two_delta)
        return np.array([1.0 / lam, 0.0]), False, "unconstrained", lam, np.array([0.0])
    a_coef = q - r * r / s  # the paper's A >= 0 (Cauchy-Schwarz); 0 when g is parallel to b
    if a_coef <= 1e-10 * q or b_coef <= 1e-10 * two_delta:
        return None

    # Lambda_a = {lambda >= 0: lambda c + r > 0} (nu > 0), Lambda_b its complement in [0, inf) (nu = 0).
    inf = math.inf
    if c > 0:
        tau = -r / c
        interval_a, interval_b = (max(0.0, tau), inf), ((0.0, tau) if tau >= 0 else None)
    elif c < 0:
        tau = -r / c
        interval_a, interval_b = ((0.0, tau) if tau > 0 else None), (max(0.0, tau), inf)
    else:
        interval_a, interval_b = ((0.0, inf), None) if r > 0 else (None, (0.0, inf))

    def f_a(lam: float) -> float:
        return -0.5 * (a_coef / lam + b_coef * lam) + r * c / s if lam > 0 else -inf

    def f_b(lam: float) -> float:
        return -0.5 * (q / lam + two_delta * lam) if lam > 0 else -inf

    candidates = []
    if interval_a is not None:
        lam_a = min(max(math.sqrt(a_coef / b_coef), interval_a[0]), interval_a[1])
        candidates.append((f_a(lam_a), lam_a))
    if interval_b is not None:
        lam_b = min(max(math.sqrt(q / two_delta), interval_b[0]), interval_b[1])
        candidates.append((f_b(lam_b), lam_b))
    value, lam = max(candidates)
    if not (math.isfinite(value) and math.isfinite(lam) and lam > 0):
        return None
    nu = max(0.0, lam * c + r) / s
    case = "constrained" if nu > 0 else "unconstrained"
    return np.array([1.0 / lam, -nu / lam]), False, case, lam, np.array([nu])


# --- p >= 1: exact active-set enumeration in the span -----------------------------------------------------


def _solve_in_span(q: float, r: np.ndarray, S: np.ndarray, c: np.ndarray, max_kl: float) -> _Solution:
    """The step problem in the span of H^-1 g and H^-1 B_i, exactly (see the module docstring)."""
    p = c.shape[0]
    gram = np.block([[np.array([[q]]), r[None, :]], [r[:, None], S]])
    eigenvalues, eigenvectors = np.linalg.eigh(gram)
    top = max(float(eigenvalues.max()), 0.0)
    keep = eigenvalues > _RANK_TOL * top if top > 0 else np.zeros_like(eigenvalues, dtype=bool)
    radius = math.sqrt(2.0 * max_kl)
    if not keep.any():  # g = 0 and B = 0: no step changes anything to first order
        feasible = p == 0 or float(c.max()) <= 0.0
        return (np.zeros(p + 1), not feasible, "unconstrained" if feasible else "recovery", 0.0, np.zeros(p))
    roots = np.sqrt(eigenvalues[keep])
    basis = eigenvectors[:, keep]  # (p + 1, k)
    factor = roots[:, None] * basis.T  # U, (k, p + 1): G = U^T U on the kept directions
    objective = factor[:, 0]  # u_0
    rows = factor[:, 1:].T  # W, (p, k): the constraint rows u_i
    row_scale = float(np.linalg.norm(rows, axis=1).max()) if p else 0.0
    tol = _FEASIBILITY_TOL * (float(np.abs(c).max(initial=0.0)) + radius * row_scale) + 1e-300

    recovery, z_recovery, recovery_multipliers = False, np.zeros(keep.sum()), np.zeros(p)
    if p:
        worst, z_recovery, recovery_multipliers = _least_violation(rows, c, radius, tol)
        recovery = worst > tol
    if recovery:
        z, case, trust_multiplier, cost_multipliers = z_recovery, "recovery", 0.0, recovery_multipliers
    else:
        found = _maximise(objective, rows, c, radius, tol)
        if found is None:  # only by rounding on a feasible set that is (nearly) a single point
            z, trust_multiplier, cost_multipliers = z_recovery, 0.0, np.zeros(p)
            case = "constrained"
        else:
            z, trust_multiplier, cost_multipliers = found
            binding = p > 0 and float((c + rows @ z).max()) >= -tol
            case = "constrained" if binding else "unconstrained"
    coefficients = basis @ (z / roots)  # a with U a = z
    return coefficients, recovery, case, trust_multiplier, cost_multipliers


def _affine_ball_maximisers(direction: np.ndarray, rows: np.ndarray, values: np.ndarray, radius: float,
                            tol: float) -> list[tuple[np.ndarray, float]]:
    """Candidates for max direction.z s.t. rows z = values, |z| <= radius, with their ball multiplier.

    Returns [] when the affine set misses the ball (or is inconsistent), else the minimum-norm point v
    of the affine set (multiplier 0: the maximiser when the objective is flat on it) and, when the
    objective is not flat, v + rho u_perp / |u_perp| (multiplier |u_perp| / rho), rho = sqrt(R^2 - |v|^2).
    """
    if rows.shape[0] == 0:
        v = np.zeros_like(direction)
        perpendicular = direction
    else:
        left, singular, right = np.linalg.svd(rows, full_matrices=False)
        rank = singular > _RANK_TOL * singular.max() if singular.max() > 0 else np.zeros_like(singular, dtype=bool)
        left, singular, right = left[:, rank], singular[rank], right[rank]
        v = right.T @ ((left.T @ values) / singular)
        if np.abs(rows @ v - values).max() > tol:
            return []  # dependent rows asking for different values
        perpendicular = direction - right.T @ (right @ direction)
    excess = float(v @ v) - radius * radius
    if excess > _FEASIBILITY_TOL * radius * radius:
        return []
    if excess > 0:  # outside the ball by rounding only (a tangent affine set): onto the sphere
        v = v * (radius / math.sqrt(float(v @ v)))
    rho = math.sqrt(max(-excess, 0.0))
    candidates = [(v, 0.0)]
    norm = float(np.linalg.norm(perpendicular))
    if norm > _RANK_TOL * float(np.linalg.norm(direction)) and norm > 0:
        candidates.append((v + rho * perpendicular / norm, norm / max(rho, _RANK_TOL * radius)))
    return candidates


def _multipliers(direction: np.ndarray, rows: np.ndarray, z: np.ndarray, ball_multiplier: float) -> np.ndarray:
    """beta with direction = ball_multiplier z + rows^T beta (least squares; exact at a KKT point)."""
    if rows.shape[0] == 0:
        return np.zeros(0)
    return np.linalg.lstsq(rows.T, direction - ball_multiplier * z, rcond=None)[0]


def _better(value: float, norm: float, best: Optional[tuple], tie: float, maximise: bool) -> bool:
    if best is None:
        return True
    gain = value - best[0] if maximise else best[0] - value
    return gain > tie or (gain >= -tie and norm < best[1])


def _maximise(objective: np.ndarray, rows: np.ndarray, c: np.ndarray, radius: float,
              tol: float) -> Optional[tuple[np.ndarray, float, np.ndarray]]:
    """argmax objective.z s.t. c + rows z <= 0, |z| <= radius: (z, lambda*, nu*), None if no candidate is feasible."""
    p = c.shape[0]
    tie = _TIE_TOL * radius * float(np.linalg.norm(objective)) + 1e-300
    best = None
    for size in range(p + 1):
        for active in itertools.combinations(range(p), size):
            index = list(active)
            for z, lam in _affine_ball_maximisers(objective, rows[index], -c[index], radius, tol):
                if p and float((c + rows @ z).max()) > tol:
                    continue
                value, norm = float(objective @ z), float(np.linalg.norm(z))
                if _better(value, norm, best, tie, maximise=True):
                    best = (value, norm, z, lam, index)
    if best is None:
        return None
    _, _, z, lam, index = best
    nu = np.zeros(p)
    nu[index] = np.maximum(_multipliers(objective, rows[index], z, lam), 0.0)
    return z, lam, nu


def _least_violation(rows: np.ndarray, c: np.ndarray, radius: float,
                     tol: float) -> tuple[float, np.ndarray, np.ndarray]:
    """min over |z| <= radius of max_i (c_i + rows_i.z): (value, z, nu with z = -rows^T nu)."""
    p = c.shape[0]
    tie = _TIE_TOL * (float(np.abs(c).max()) + radius * float(np.linalg.norm(rows, axis=1).max())) + 1e-300
    best = None
    for size in range(1, p + 1):
        for active in itertools.combinations(range(p), size):
            pivot, others = active[0], list(active[1:])
            # On {z: c_i + rows_i.z equal for i in A}, the maximum is c_pivot + rows_pivot.z: minimise it.
            differences = rows[others] - rows[pivot]
            offsets = c[pivot] - c[others]
            for z, lam in _affine_ball_maximisers(-rows[pivot], differences, offsets, radius, tol):
                value, norm = float((c + rows @ z).max()), float(np.linalg.norm(z))
                if _better(value, norm, best, tie, maximise=False):
                    best = (value, norm, z, lam, pivot, others)
    value, _, z, lam, pivot, others = best
    nu = np.zeros(p)
    if lam > 0:  # -rows_pivot = lam z + differences^T beta  =>  z = -rows_A^T w / lam, sum(w) = 1
        beta = _multipliers(-rows[pivot], rows[others] - rows[pivot], z, lam)
        nu[pivot] = (1.0 - beta.sum()) / lam
        nu[others] = beta / lam
    return value, z, np.maximum(nu, 0.0)


# --- the policy step --------------------------------------------------------------------------------------


class CPOStepInfo(NamedTuple):
    surrogate: float
    """Reward surrogate at the old policy (the mean reward advantage), before the step."""
    improvement: float
    """Reward surrogate gain of the accepted step (0 when no step)."""
    kl: float
    """Mean KL of the accepted step (0 when none)."""
    step_fraction: float
    """Accepted fraction of the solved step (0 = no step)."""
    solution: CPOStep
    """The linearised problem's solution (case, recovery, dual variables)."""

    def columns(self, cost_names: tuple[str, ...]) -> dict[str, float | str]:
        """metrics.csv columns: cpo_case and nu_<name> (the cost constraints' multipliers)."""
        row: dict[str, float | str] = {"cpo_case": self.solution.case}
        row.update({f"nu_{name}": float(v) for name, v in zip(cost_names, self.solution.cost_multipliers)})
        return row


def cpo_step(policy: Policy, batch: PolicyBatch, constraint_values: np.ndarray, max_kl: float,
             cg_iterations: int, cg_damping: float, line_search_steps: int, line_search_backtrack: float,
             fvp_subsample: int = 1, cost_gradient_scale: float = 1.0) -> CPOStepInfo:
    """One CPO update of ``policy``: solve the linearised problem, then a backtracking line search.

    ``batch.advantages`` holds the reward advantage in column 0 and the p cost advantages after it;
    ``constraint_values`` are c_i = J_i - d_i. g and B_i are the gradients of the surrogates
    mean_j [pi_w(a_j|s_j) / pi_old(a_j|s_j) A_kj]; B is multiplied by ``cost_gradient_scale`` so that
    B x predicts the change of J_i in the units of c. The training loop (``cpo_cost_units="episode"``,
    the default) uses J_i = the mean undiscounted cost per finished episode, as CRPO's J_i, raw
    (unstandardised) cost advantages, and the scale = batch samples / finished episodes: the
    per-sample surrogate's gradient times the samples per episode is the gradient of the episode
    cost. ``cpo_cost_units="omnisafe"`` uses standardised cost advantages and scale 1, as OmniSafe.
    The line search (paper, Section 6.1; OmniSafe's _cpo_search_step) tries fractions
    backtrack^j of the step and keeps the first whose mean KL is <= max_kl, whose every cost surrogate
    rises by at most max(0, -c_i) (scaled like B) and, when the old policy satisfies every constraint
    and no recovery is needed, whose reward surrogate does not fall; else no step.
    """
    params = list(policy.parameters())
    obs, actions = batch.observations, batch.actions
    num_costs = batch.advantages.shape[1] - 1
    c = np.asarray(constraint_values, dtype=np.float64).reshape(-1)
    if c.shape != (num_costs,):
        raise ValueError(f"cpo_step: {num_costs} cost advantage columns but {c.shape[0]} constraint values")
    dist_params = policy.distribution_params(obs)
    log_prob = policy.log_prob_of(dist_params, actions)
    old_params, old_log_prob = dist_params.detach(), log_prob.detach()

    def surrogates_of(log_prob: torch.Tensor) -> torch.Tensor:
        return (torch.exp(log_prob - old_log_prob)[:, None] * batch.advantages).mean(0)  # (1 + p,)

    surrogates = surrogates_of(log_prob)
    gradients = [flat_grad(surrogates[k], params, retain_graph=k < num_costs) for k in range(1 + num_costs)]
    g = gradients[0].double().numpy()
    B = cost_gradient_scale * torch.stack(gradients[1:]).double().numpy() if num_costs else np.zeros((0, g.shape[0]))
    fvp_obs, fvp_old_params = obs[::fvp_subsample], old_params[::fvp_subsample]
    fvp = fisher_vector_product(lambda: policy.kl(fvp_obs, fvp_old_params), params, cg_damping)
    dtype = gradients[0].dtype

    def hvp(v: np.ndarray) -> np.ndarray:
        return fvp(torch.from_numpy(v).to(dtype)).double().numpy()

    solution = solve_cpo_step(g, B, c, hvp, max_kl, cg_iterations)
    before = surrogates.detach().double().numpy()
    old_flat = flat_parameters(policy)
    full_step = torch.from_numpy(solution.step).to(old_flat.dtype)
    allowance = np.maximum(0.0, -c)
    check_reward = not solution.recovery and bool(np.all(c <= 0))
    for j in range(line_search_steps):
        fraction = line_search_backtrack**j
        set_flat_parameters(policy, old_flat + fraction * full_step)
        with torch.no_grad():
            new_params = policy.distribution_params(obs)
            after = surrogates_of(policy.log_prob_of(new_params, actions)).double().numpy()
            kl = float(policy.kl_of(old_params, new_params))
        change = after - before
        if (math.isfinite(kl) and kl <= max_kl and np.all(cost_gradient_scale * change[1:] <= allowance)
                and (not check_reward or change[0] >= 0)):
            return CPOStepInfo(float(before[0]), float(change[0]), kl, fraction, solution)
    set_flat_parameters(policy, old_flat)
    return CPOStepInfo(float(before[0]), 0.0, 0.0, 0.0, solution)


class CPOPolicyStep:
    """:func:`cpo_step` as a :class:`algos.core.PolicyStep`: the constraints c_i = J_i - d_i from the context.

    ``cost_units="episode"`` (the default) keeps the cost advantages raw and scales B by the batch's
    samples per finished episode, so that B x predicts the change of J_i, the units of c; ``"omnisafe"``
    standardises them and uses c as is, as OmniSafe's cpo.py does (mixing the two units).
    """

    def __init__(self, policy: Policy, cost_names: Sequence[str], max_kl: float, cg_iterations: int,
                 cg_damping: float, line_search_steps: int, line_search_backtrack: float,
                 fvp_subsample: int = 1, cost_units: str = "episode", standardize_cost_advantages: bool = True):
        self.policy, self.cost_names = policy, tuple(cost_names)
        self.max_kl, self.cg_iterations, self.cg_damping = max_kl, cg_iterations, cg_damping
        self.line_search_steps, self.line_search_backtrack = line_search_steps, line_search_backtrack
        self.fvp_subsample = fvp_subsample
        self.episode_units = cost_units == "episode"
        self.standardizes_cost_advantages = standardize_cost_advantages and not self.episode_units
        self.last: Optional[CPOStepInfo] = None

    def step(self, batch: PolicyBatch, target: StepTarget, context: StepContext) -> CPOStepInfo:
        refuse_request("CPO's step", target)
        # c_i = J_i - d_i in undiscounted episode cost. With raw cost advantages the surrogate's
        # gradient B_i is per sample; times the samples per finished episode it predicts the change of
        # J_i (an episode's cost is the sum of its steps' costs), the units of c.
        samples = batch.observations.shape[0]
        scale = samples / max(context.episodes, 1) if self.episode_units else 1.0
        self.last = cpo_step(self.policy, batch, context.estimates - context.cost_limits, self.max_kl,
                             self.cg_iterations, self.cg_damping, self.line_search_steps,
                             self.line_search_backtrack, self.fvp_subsample, scale)
        return self.last

    def columns(self) -> dict[str, float | str]:
        return {} if self.last is None else self.last.columns(self.cost_names)

    def state_dict(self) -> Optional[dict]:
        return None

    def load_state_dict(self, state: Optional[dict]) -> None:
        pass
