"""CPO's step solver against independent computations: scipy's SLSQP on the same problem with an
explicit H, the paper's closed forms solved by hand with np.linalg.solve, and the TRPO step."""

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from algos.core import PolicyBatch, StepTarget
from algos.cpo import cpo_step, solve_cpo_step
from algos.networks import CategoricalPolicy, flat_parameters
from algos.trpo import trpo_step

torch.set_num_threads(1)


def random_problem(rng, n, p):
    m = rng.normal(size=(n, n))
    hessian = m @ m.T / n + 0.3 * np.eye(n)  # SPD, moderately conditioned
    return hessian, rng.normal(size=n), rng.normal(size=(p, n))


def slsqp_step(g, B, c, hessian, max_kl):
    """argmax g.x s.t. 0.5 x.H x <= max_kl, c + B x <= 0, by SLSQP."""
    constraints = [
        {"type": "ineq", "fun": lambda x: max_kl - 0.5 * x @ hessian @ x, "jac": lambda x: -hessian @ x},
        {"type": "ineq", "fun": lambda x: -(c + B @ x), "jac": lambda x: -B},
    ]
    result = scipy.optimize.minimize(lambda x: -g @ x, np.zeros(len(g)), jac=lambda x: -g, method="SLSQP",
                                     constraints=constraints, options={"ftol": 1e-12, "maxiter": 1000})
    assert result.success, result.message
    return result.x


def slsqp_least_violation(B, c, hessian, max_kl):
    """min over 0.5 x.H x <= max_kl of max_i (c_i + B_i.x), as min t s.t. c + B x <= t: (x, t)."""
    n = B.shape[1]
    constraints = [
        {"type": "ineq", "fun": lambda y: max_kl - 0.5 * y[:n] @ hessian @ y[:n],
         "jac": lambda y: np.r_[-hessian @ y[:n], 0.0]},
        {"type": "ineq", "fun": lambda y: y[n] - (c + B @ y[:n]), "jac": lambda y: np.c_[-B, np.ones(len(c))]},
    ]
    result = scipy.optimize.minimize(lambda y: y[n], np.r_[np.zeros(n), c.max()], jac=lambda y: np.r_[np.zeros(n), 1.0],
                                     method="SLSQP", constraints=constraints, options={"ftol": 1e-12, "maxiter": 1000})
    assert result.success, result.message
    return result.x[:n], result.x[n]


@pytest.mark.parametrize("p", [1, 2, 3])
def test_step_matches_slsqp_on_random_feasible_and_infeasible_problems(p):
    rng = np.random.default_rng(p)
    outcomes = {"feasible": 0, "infeasible": 0}
    for _ in range(24):
        n = 6
        hessian, g, B = random_problem(rng, n, p)
        c = rng.normal(size=p) * rng.choice([0.1, 1.0, 3.0])
        max_kl = float(rng.choice([0.01, 0.1, 1.0]))
        result = solve_cpo_step(g, B, c, lambda v, h=hessian: h @ v, max_kl, cg_iterations=n)
        recovery_step, least_violation = slsqp_least_violation(B, c, hessian, max_kl)
        assert abs(least_violation) > 1e-6  # no near-tangent problem: SLSQP decides feasibility clearly
        infeasible = least_violation > 0
        assert result.recovery == infeasible
        expected = recovery_step if infeasible else slsqp_step(g, B, c, hessian, max_kl)
        np.testing.assert_allclose(result.step, expected, atol=1e-6 * (1 + np.abs(expected).max()))
        assert 0.5 * result.step @ hessian @ result.step <= max_kl * (1 + 1e-6)
        if not infeasible:
            assert (c + B @ result.step).max() <= 1e-8
        outcomes["infeasible" if infeasible else "feasible"] += 1
    assert min(outcomes.values()) >= 5, outcomes  # both kinds were really tested


def test_single_constraint_step_matches_hand_solved_two_dimensional_problem():
    """H = I, g = (1, 0.1), b = (1, 0), c = -0.5, delta = 2: max x1 + 0.1 x2 s.t. x1 <= 0.5, |x|^2 <= 4.

    By hand: x = (0.5, sqrt(3.75)); x = (g - nu b) / lambda gives lambda = 0.1 / sqrt(3.75), nu = 1 - 0.5 lambda.
    (With the appendix's min-form r plugged in with the ascent gradient's sign, as OmniSafe's cpo.py does,
    the closed form picks lambda = -2 here.)
    """
    result = solve_cpo_step(np.array([1.0, 0.1]), np.array([[1.0, 0.0]]), np.array([-0.5]), lambda v: v, 2.0, 2)
    lam = 0.1 / math.sqrt(3.75)
    np.testing.assert_allclose(result.step, [0.5, math.sqrt(3.75)], rtol=1e-12)
    assert result.case == "constrained" and not result.recovery
    assert result.trust_multiplier == pytest.approx(lam, rel=1e-12)
    np.testing.assert_allclose(result.cost_multipliers, [1 - 0.5 * lam], rtol=1e-12)
    assert result.predicted_kl == pytest.approx(2.0, rel=1e-12)


def test_single_constraint_recovery_is_the_papers_closed_form():
    rng = np.random.default_rng(10)
    hessian, g, B = random_problem(rng, 5, 1)
    b = B[0]
    h_inv_b = np.linalg.solve(hessian, b)
    max_kl = 0.02
    c = np.array([2.0 * math.sqrt(2 * max_kl * (b @ h_inv_b))])  # twice the most the region can lower it
    result = solve_cpo_step(g, B, c, lambda v: hessian @ v, max_kl, cg_iterations=5)
    assert result.recovery and result.case == "recovery"
    expected = -math.sqrt(2 * max_kl / (b @ h_inv_b)) * h_inv_b
    np.testing.assert_allclose(result.step, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(result.cost_multipliers, [math.sqrt(2 * max_kl / (b @ h_inv_b))], rtol=1e-10)


@pytest.mark.parametrize("p", [1, 3])
def test_inactive_constraints_give_the_trpo_step(p):
    rng = np.random.default_rng(20 + p)
    hessian, g, B = random_problem(rng, 7, p)
    max_kl = 0.01
    h_inv_g = np.linalg.solve(hessian, g)
    trpo = math.sqrt(2 * max_kl / (g @ h_inv_g)) * h_inv_g
    result = solve_cpo_step(g, B, np.full(p, -100.0), lambda v: hessian @ v, max_kl, cg_iterations=7)
    assert result.case == "unconstrained" and not result.recovery
    np.testing.assert_allclose(result.step, trpo, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(result.cost_multipliers, np.zeros(p))
    # Constraints that the TRPO step satisfies with a margin of 0.01 (some may not hold at x = 0): still TRPO's step.
    near = solve_cpo_step(g, B, -(B @ trpo) - 0.01, lambda v: hessian @ v, max_kl, cg_iterations=7)
    assert near.case == "unconstrained"
    np.testing.assert_allclose(near.step, trpo, rtol=1e-10, atol=1e-13)


def test_closed_form_for_one_constraint_agrees_with_the_general_solver():
    """The same constraint given twice (dependent rows) goes through the active-set solver for p > 1."""
    rng = np.random.default_rng(30)
    for _ in range(20):
        hessian, g, B = random_problem(rng, 6, 1)
        c = rng.normal(size=1)
        hvp = lambda v, h=hessian: h @ v  # noqa: E731
        single = solve_cpo_step(g, B, c, hvp, 0.05, cg_iterations=6)
        twice = solve_cpo_step(g, np.vstack([B, B]), np.r_[c, c], hvp, 0.05, cg_iterations=6)
        assert single.recovery == twice.recovery and single.case == twice.case
        np.testing.assert_allclose(twice.step, single.step, atol=1e-9 * (1 + np.abs(single.step).max()))


def test_dependent_rows_the_tighter_constraint_decides():
    rng = np.random.default_rng(40)
    hessian, g, B = random_problem(rng, 6, 1)
    hvp = lambda v: hessian @ v  # noqa: E731
    tight = solve_cpo_step(g, B, np.array([0.05]), hvp, 0.05, 6)
    both = solve_cpo_step(g, np.vstack([B, 2 * B]), np.array([-1.0, 0.1]), hvp, 0.05, 6)  # 2b.x <= -0.1: b.x <= -0.05
    np.testing.assert_allclose(both.step, tight.step, atol=1e-10)


def test_jointly_infeasible_constraints_take_the_least_violation_step():
    """b.x <= -0.05 and -b.x <= -0.05 are each feasible but not together: the best is b.x = 0, x = 0."""
    rng = np.random.default_rng(50)
    hessian, g, B = random_problem(rng, 6, 1)
    result = solve_cpo_step(g, np.vstack([B, -B]), np.array([0.05, 0.05]), lambda v: hessian @ v, 1.0, 6)
    assert result.recovery and np.all(np.isfinite(result.step))
    np.testing.assert_allclose(result.step, np.zeros(6), atol=1e-12)


def test_degenerate_inputs_give_finite_sensible_steps():
    rng = np.random.default_rng(60)
    hessian, g, B = random_problem(rng, 5, 1)
    hvp = lambda v: hessian @ v  # noqa: E731
    b = B[0]
    h_inv_g, h_inv_b = np.linalg.solve(hessian, g), np.linalg.solve(hessian, b)
    trpo = math.sqrt(2 * 0.05 / (g @ h_inv_g)) * h_inv_g
    # Zero cost gradients: the constraint cannot change; it holds (TRPO) or nothing helps (no step).
    np.testing.assert_allclose(solve_cpo_step(g, np.zeros((2, 5)), np.array([-1.0, -2.0]), hvp, 0.05, 5).step, trpo,
                               rtol=1e-10)
    stuck = solve_cpo_step(g, np.zeros((1, 5)), np.array([1.0]), hvp, 0.05, 5)
    assert stuck.recovery and np.array_equal(stuck.step, np.zeros(5))
    # Zero reward gradient: the smallest feasible step (0 when 0 is feasible, else onto the plane).
    np.testing.assert_array_equal(solve_cpo_step(np.zeros(5), B, np.array([-0.1]), hvp, 0.05, 5).step, np.zeros(5))
    onto_plane = solve_cpo_step(np.zeros(5), B, np.array([0.1]), hvp, 0.05, 5)
    np.testing.assert_allclose(onto_plane.step, -0.1 / (b @ h_inv_b) * h_inv_b, rtol=1e-9)
    assert not onto_plane.recovery and onto_plane.case == "constrained"
    # Reward gradient parallel to the cost's: go up to the plane and no further.
    parallel = solve_cpo_step(2 * b, B, np.array([-0.1]), hvp, 0.05, 5)
    np.testing.assert_allclose(parallel.step, 0.1 / (b @ h_inv_b) * h_inv_b, rtol=1e-9)
    # Everything zero.
    nothing = solve_cpo_step(np.zeros(5), np.zeros((2, 5)), np.array([0.5, -1.0]), hvp, 0.05, 5)
    assert nothing.recovery and np.array_equal(nothing.step, np.zeros(5))
    for result in (stuck, onto_plane, parallel, nothing):
        assert np.all(np.isfinite(result.cost_multipliers)) and math.isfinite(result.trust_multiplier)


def test_few_cg_iterations_are_close_on_a_well_conditioned_hessian():
    rng = np.random.default_rng(70)
    q, _ = np.linalg.qr(rng.normal(size=(60, 60)))
    hessian = q @ np.diag(rng.uniform(1.0, 2.0, size=60)) @ q.T
    g, B, c = rng.normal(size=60), rng.normal(size=(2, 60)), np.array([0.3, -0.2])
    exact = solve_cpo_step(g, B, c, lambda v: hessian @ v, 0.05, cg_iterations=60)
    approximate = solve_cpo_step(g, B, c, lambda v: hessian @ v, 0.05, cg_iterations=10)
    assert np.linalg.norm(approximate.step - exact.step) < 1e-5 * np.linalg.norm(exact.step)


def _toy_batch(seed=0, n=256):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    actions = torch.randint(0, 2, (n,), generator=g)
    reward_adv = torch.where((obs[:, 0] > 0) == (actions == 1), 1.0, -1.0)
    cost_adv = torch.where(actions == 1, 1.0, -1.0) + 0.1 * torch.randn(n, generator=g)
    return PolicyBatch(obs, actions, torch.stack([reward_adv, cost_adv], dim=1))


def test_cpo_step_with_a_slack_constraint_is_the_trpo_step():
    batch = _toy_batch()
    steps = []
    for use_cpo in (False, True):
        torch.manual_seed(0)
        policy = CategoricalPolicy(4, 2, (8,))
        before = flat_parameters(policy)
        if use_cpo:
            info = cpo_step(policy, batch, np.array([-1e6]), 0.01, 10, 0.1, 10, 0.8)
            assert info.solution.case == "unconstrained" and info.step_fraction > 0 and 0 < info.kl <= 0.01
        else:
            trpo_step(policy, batch, StepTarget(np.array([1.0, 0.0])), 0.01, 10, 0.1, 10, 0.8)
        steps.append(flat_parameters(policy) - before)
    np.testing.assert_allclose(steps[1].numpy(), steps[0].numpy(), rtol=1e-3, atol=1e-6)


def test_cpo_step_with_a_violated_constraint_lowers_the_cost_surrogate():
    batch = _toy_batch(seed=1)
    torch.manual_seed(0)
    policy = CategoricalPolicy(4, 2, (8,))
    old_log_prob = policy.log_prob(batch.observations, batch.actions).detach()
    info = cpo_step(policy, batch, np.array([5.0]), 0.01, 10, 0.1, 10, 0.8)
    assert info.solution.recovery and info.step_fraction > 0 and 0 < info.kl <= 0.01
    with torch.no_grad():
        ratio = torch.exp(policy.log_prob(batch.observations, batch.actions) - old_log_prob)
    assert float((ratio * batch.advantages[:, 1]).mean() - batch.advantages[:, 1].mean()) < 0
    assert set(info.columns(("angle",))) == {"cpo_case", "nu_angle"}
