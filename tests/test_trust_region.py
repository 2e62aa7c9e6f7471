"""The trust-region pieces against independent computations: np.linalg.solve, an explicit Fisher."""

import copy
import math

import numpy as np
import torch

from algos.core import PolicyBatch
from algos.core import StepTarget as PlainTarget
from algos.networks import CategoricalPolicy, GaussianPolicy, flat_parameters
from algos.trpo import trpo_step
from algos.trust_region import backtracking_line_search, conjugate_gradient, fisher_vector_product, flat_grad
from algos.variants.crpo_projected import Protection, protected_trpo_step

torch.set_num_threads(1)


def StepTarget(weights, **protection):
    """A step target; with protection keywords, the projected variant's request (algos.variants)."""
    return PlainTarget(weights, request=Protection(**protection) if protection else None)


def _step(policy, batch, target, *args, **kwargs):
    """The paper's trpo_step for a plain target, the variant's step for a protected one."""
    if target.request is None and "cost_units" not in kwargs:
        return trpo_step(policy, batch, target, *args, **kwargs)
    return protected_trpo_step(policy, batch, target, *args, **kwargs)


def test_conjugate_gradient_matches_numpy_solve_on_spd_matrix():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(30, 30))
    a = m @ m.T + 30 * np.eye(30)  # SPD, moderately conditioned
    b = rng.normal(size=30)
    a_t = torch.tensor(a)
    x = conjugate_gradient(lambda v: a_t @ v, torch.tensor(b), iterations=30, residual_tol=1e-24)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)


def test_conjugate_gradient_ten_iterations_is_close_on_well_conditioned_matrix():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(200, 200)))
    a = q @ np.diag(rng.uniform(1.0, 2.0, size=200)) @ q.T  # condition number <= 2
    b = rng.normal(size=200)
    x = conjugate_gradient(lambda v: torch.tensor(a) @ v, torch.tensor(b), iterations=10)
    exact = np.linalg.solve(a, b)
    assert np.linalg.norm(x.numpy() - exact) / np.linalg.norm(exact) < 1e-6


def _explicit_fisher_categorical(policy, obs):
    """F = mean_s sum_a pi(a|s) grad log pi(a|s) grad log pi(a|s)^T, by per-sample autograd."""
    params = list(policy.parameters())
    n = sum(p.numel() for p in params)
    fisher = torch.zeros(n, n, dtype=torch.float64)
    with torch.no_grad():
        probs = policy.distribution_params(obs).exp()
    for j in range(obs.shape[0]):
        for a in range(probs.shape[1]):
            log_prob = policy.log_prob(obs[j:j + 1], torch.tensor([a]))[0]
            g = flat_grad(log_prob, params).double()
            fisher += probs[j, a].double() * torch.outer(g, g)
    return fisher / obs.shape[0]


def test_fisher_vector_product_matches_explicit_fisher_matrix_categorical():
    torch.manual_seed(0)
    policy = CategoricalPolicy(obs_dim=3, num_actions=3, hidden_sizes=(4,))
    for p in policy.parameters():  # move away from the near-uniform initialisation
        p.data.normal_(0.0, 0.7)
    obs = torch.randn(7, 3)
    with torch.no_grad():
        old = policy.distribution_params(obs)
    params = list(policy.parameters())
    fvp = fisher_vector_product(lambda: policy.kl(obs, old), params, damping=0.0)
    fisher = _explicit_fisher_categorical(policy, obs)
    for seed in range(3):
        v = torch.randn(fisher.shape[0], generator=torch.Generator().manual_seed(seed))
        np.testing.assert_allclose(fvp(v).double().numpy(), (fisher @ v.double()).numpy(),
                                   rtol=1e-4, atol=1e-6)
    damped = fisher_vector_product(lambda: policy.kl(obs, old), params, damping=0.1)
    v = torch.ones(fisher.shape[0])
    np.testing.assert_allclose(damped(v).numpy(), (fisher @ v.double()).numpy() + 0.1, rtol=1e-4,
                               atol=1e-5)


def test_fisher_vector_product_matches_explicit_fisher_matrix_gaussian():
    """For a Gaussian, F = mean_s J^T diag(1/sigma^2, 2) J over (mean, log_std): closed form."""
    torch.manual_seed(1)
    policy = GaussianPolicy(obs_dim=2, action_dim=1, hidden_sizes=(3,), initial_log_std=-0.3)
    for p in policy.mean_net.parameters():
        p.data.normal_(0.0, 0.5)
    obs = torch.randn(5, 2)
    with torch.no_grad():
        old = policy.distribution_params(obs)
    params = list(policy.parameters())
    n = sum(p.numel() for p in params)
    fisher = torch.zeros(n, n, dtype=torch.float64)
    sigma2 = math.exp(2 * -0.3)
    for j in range(obs.shape[0]):
        g_mean = flat_grad(policy.mean_net(obs[j:j + 1])[0, 0], params).double()
        g_log_std = flat_grad(policy.log_std[0] * 1.0, params).double()
        fisher += torch.outer(g_mean, g_mean) / sigma2 + 2.0 * torch.outer(g_log_std, g_log_std)
    fisher /= obs.shape[0]
    fvp = fisher_vector_product(lambda: policy.kl(obs, old), params, damping=0.0)
    v = torch.randn(n, generator=torch.Generator().manual_seed(3))
    np.testing.assert_allclose(fvp(v).double().numpy(), (fisher @ v.double()).numpy(), rtol=1e-4,
                               atol=1e-6)


def test_line_search_takes_first_fraction_within_kl_that_improves():
    old = torch.zeros(2)
    step = torch.tensor([1.0, 0.0])

    def evaluate(x):  # surrogate improves for any positive x[0]; KL = x0^2
        return float(x[0]), float(x[0] ** 2)

    new, result = backtracking_line_search(evaluate, old, step, 0.0, max_kl=0.5, steps=10,
                                           backtrack=0.5)
    assert result.accepted and result.fraction == 0.5  # 1.0 has KL 1 > 0.5, 0.5 has KL 0.25
    assert torch.equal(new, torch.tensor([0.5, 0.0]))


def test_line_search_takes_no_step_when_nothing_improves():
    old = torch.tensor([1.0, 2.0])
    new, result = backtracking_line_search(lambda x: (-1.0, 0.0), old, torch.ones(2), 0.0,
                                           max_kl=0.01, steps=5, backtrack=0.8)
    assert not result.accepted and result.fraction == 0.0
    assert torch.equal(new, old)


def _toy_batch(seed=0, n=256):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    actions = torch.randint(0, 2, (n,), generator=g)
    # Advantage columns: reward likes action 1 when obs[0] > 0; the cost likes action 0 everywhere.
    reward_adv = torch.where((obs[:, 0] > 0) == (actions == 1), 1.0, -1.0)
    cost_adv = torch.where(actions == 1, 1.0, -1.0) + 0.1 * torch.randn(n, generator=g)
    return PolicyBatch(obs, actions, torch.stack([reward_adv, cost_adv], dim=1))


def test_trpo_step_stays_within_kl_and_improves_surrogate():
    torch.manual_seed(0)
    policy = CategoricalPolicy(4, 2, (16, 16))
    batch = _toy_batch()
    with torch.no_grad():
        old = policy.distribution_params(batch.observations)
    info = trpo_step(policy, batch, StepTarget(np.array([1.0, 0.0])), max_kl=0.01,
                     cg_iterations=10, cg_damping=0.1, line_search_steps=10,
                     line_search_backtrack=0.8)
    assert info.step_fraction > 0 and info.improvement > 0
    with torch.no_grad():
        kl = float(policy.kl(batch.observations, old))
    assert 0 < kl <= 0.01 + 1e-9
    assert abs(kl - info.kl) < 1e-6


def test_projected_cost_step_does_not_lower_reward_to_first_order():
    """A cost step whose plain direction lowers the reward, projected: g_r . step ~ 0, cost still descends."""
    torch.manual_seed(0)
    batch = _toy_batch(seed=2)
    steps = {}
    for preserve in (False, True):
        torch.manual_seed(0)
        policy = CategoricalPolicy(4, 2, (16, 16))
        params = list(policy.parameters())
        log_prob = policy.log_prob(batch.observations, batch.actions)
        g_reward = flat_grad((log_prob * batch.advantages[:, 0]).mean(), params, retain_graph=True)
        g_cost = flat_grad((log_prob * batch.advantages[:, 1]).mean(), params)
        before = flat_parameters(policy)
        target = StepTarget(np.array([0.0, -1.0]), preserve_reward=True) if preserve else StepTarget(np.array([0.0, -1.0]))
        info = _step(policy, batch, target, 0.01, 10, 0.1, 10, 0.8)
        steps[preserve] = (flat_parameters(policy) - before, info)
    plain, _ = steps[False]
    projected, info = steps[True]
    assert float(g_reward @ plain) < 0  # the plain cost step lowers the reward here
    assert info.projected
    assert abs(float(g_reward @ projected)) < 0.05 * abs(float(g_reward @ plain))
    assert float(g_cost @ projected) < 0  # and the projected step still lowers the cost


# --- the projected rectification against an explicit Fisher matrix ------------------------------------------

PROJECTION_DAMPING = 0.1
PROJECTION_KL = 1e-5  # small enough that the line search takes the full step (its quadratic model holds)


def _projection_problem(seed=3, n=64):
    """A tiny categorical policy (31 parameters) and a batch whose cost directions lower the reward.

    Columns: reward; cost 1, whose advantage mostly follows the reward's (descending it ends episodes,
    so to speak); cost 2, partly so. Returns the policy, the batch, the explicit damped Fisher matrix
    (float64) and the gradients g_k = mean_j grad log pi(a_j|s_j) A_jk of the three advantages.
    """
    torch.manual_seed(seed)
    policy = CategoricalPolicy(obs_dim=3, num_actions=3, hidden_sizes=(4,))
    for p in policy.parameters():  # away from the near-uniform initialisation
        p.data.normal_(0.0, 0.7)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    actions = torch.randint(0, 3, (n,), generator=g)
    reward_adv = torch.randn(n, generator=g)
    cost1_adv = reward_adv + 0.5 * torch.randn(n, generator=g)
    cost2_adv = 0.6 * reward_adv - 0.8 * cost1_adv + torch.randn(n, generator=g)
    batch = PolicyBatch(obs, actions, torch.stack([reward_adv, cost1_adv, cost2_adv], dim=1))
    fisher = _explicit_fisher_categorical(policy, obs).numpy()
    fisher += PROJECTION_DAMPING * np.eye(fisher.shape[0])  # the metric trpo_step uses: F + damping I
    params = list(policy.parameters())
    log_prob = policy.log_prob(obs, actions)
    gradients = [flat_grad((log_prob * batch.advantages[:, k]).mean(), params, retain_graph=True).double().numpy()
                 for k in range(3)]
    return policy, batch, fisher, gradients


def _trpo_step_taken(policy, batch, target):
    before = flat_parameters(policy).double().numpy()
    n = before.size
    info = _step(policy, batch, target, PROJECTION_KL, cg_iterations=3 * n, cg_damping=PROJECTION_DAMPING,
                 line_search_steps=10, line_search_backtrack=0.8)
    return flat_parameters(policy).double().numpy() - before, info


def _full_step(direction, fisher):
    return math.sqrt(2 * PROJECTION_KL / (direction @ fisher @ direction)) * direction


def test_projected_cost_step_is_the_fisher_projection_solved_with_numpy():
    """The projected step: x_c = F^-1 g_c minus its F-component along x_r = F^-1 g_r, scaled to the region."""
    policy, batch, fisher, (g_r, g_c1, _) = _projection_problem()
    x = np.linalg.solve(fisher, -g_c1)  # the cost step descends cost 1: its gradient is -g_c1
    x_r = np.linalg.solve(fisher, g_r)
    assert g_r @ x < -0.5 * math.sqrt((g_r @ x_r) * (x @ fisher @ x))  # the plain step lowers the reward a lot
    expected = x - (g_r @ x) / (g_r @ x_r) * x_r
    step, info = _trpo_step_taken(policy, batch, StepTarget(np.array([0.0, -1.0, 0.0]), preserve_reward=True))
    assert info.projected and info.step_fraction == 1.0
    np.testing.assert_allclose(step, _full_step(expected, fisher), rtol=0, atol=2e-3 * np.abs(step).max())
    assert abs(g_r @ step) < 1e-3 * abs(g_r @ _full_step(x, fisher))  # g_r . d = 0 to first order
    assert -g_c1 @ step > 0  # and it still lowers the cost
    # The metric matters: the Euclidean projection of x against g_r is another direction.
    euclidean = x - (g_r @ x) / (g_r @ g_r) * g_r
    cosine = euclidean @ fisher @ expected / math.sqrt((euclidean @ fisher @ euclidean) * (expected @ fisher @ expected))
    assert cosine < 0.99


def test_projected_step_keeping_reward_and_a_cost_matches_a_quadratic_program():
    """With the reward and cost 2 protected, the step is argmin (d - x)^T F (d - x) s.t. g_r . d >= 0, -g_c2 . d >= 0,
    solved independently by SLSQP, and the answer differs from protecting the reward alone."""
    from scipy.optimize import minimize

    policy, batch, fisher, (g_r, g_c1, g_c2) = _projection_problem()
    x = np.linalg.solve(fisher, -g_c1)
    rows = np.stack([g_r, -g_c2])  # h . d >= 0 for both
    scale = np.abs(x).max()
    solution = minimize(lambda d: 0.5 * (d - x / scale) @ fisher @ (d - x / scale), x / scale,
                        jac=lambda d: fisher @ (d - x / scale), method="SLSQP",
                        constraints=[{"type": "ineq", "fun": lambda d: rows @ d, "jac": lambda d: rows}],
                        options={"ftol": 1e-14, "maxiter": 500})
    assert solution.success
    expected = solution.x * scale
    reward_only = x - (g_r @ x) / (g_r @ np.linalg.solve(fisher, g_r)) * np.linalg.solve(fisher, g_r)
    assert -g_c2 @ reward_only < 0  # protecting the reward alone would raise cost 2: the second constraint binds
    step, info = _trpo_step_taken(policy, batch, StepTarget(np.array([0.0, -1.0, 0.0]), preserve_reward=True,
                                                            preserve_costs=(1,)))
    assert info.projected and info.step_fraction == 1.0
    np.testing.assert_allclose(step, _full_step(expected, fisher), rtol=0, atol=2e-3 * np.abs(step).max())
    first_order = _full_step(x, fisher)
    assert abs(g_r @ step) < 1e-3 * abs(g_r @ first_order) and abs(g_c2 @ step) < 1e-3 * abs(g_c2 @ first_order)
    assert -g_c1 @ step > 0


def test_projection_leaves_a_step_that_harms_nothing_unchanged():
    """A reward step protecting a cost it lowers anyway is the plain reward step, bit for bit; protecting one it
    raises projects it."""
    policy, batch, fisher, (g_r, g_c1, _) = _projection_problem()
    advantages = batch.advantages.clone()
    advantages[:, 2] = -0.5 * advantages[:, 0]  # cost 2 falls whenever the reward rises
    batch = PolicyBatch(batch.observations, batch.actions, advantages)
    x_r = np.linalg.solve(fisher, g_r)
    assert -g_c1 @ x_r < 0  # the reward step raises cost 1
    reward = np.array([1.0, 0.0, 0.0])
    plain, plain_info = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(reward))
    step, info = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(reward, preserve_costs=(1,)))
    assert not info.projected and np.array_equal(step, plain)
    protected, info = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(reward, preserve_costs=(0,)))
    assert info.projected and abs(g_c1 @ protected) < 1e-3 * abs(g_c1 @ plain)
    assert g_r @ protected > 0  # still a reward step


def test_projection_min_kept_takes_the_plain_step_when_the_projection_keeps_too_little():
    """``min_kept``: the projected cost step keeps sqrt(d.Fd / x.Fx) of the natural direction's Fisher
    length (computed here from the explicit Fisher matrix); asking for more than that gives the plain
    step, bit for bit, and asking for less keeps the projection."""
    policy, batch, fisher, (g_r, g_c1, _) = _projection_problem()
    x = np.linalg.solve(fisher, -g_c1)
    x_r = np.linalg.solve(fisher, g_r)
    d = x - (g_r @ x) / (g_r @ x_r) * x_r
    kept = math.sqrt((d @ fisher @ d) / (x @ fisher @ x))
    assert 0.05 < kept < 0.95
    cost_step = np.array([0.0, -1.0, 0.0])
    plain, _ = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(cost_step))
    above, info = _trpo_step_taken(copy.deepcopy(policy), batch,
                                   StepTarget(cost_step, preserve_reward=True, min_kept=kept + 0.02))
    assert not info.projected and np.array_equal(above, plain)
    below, info = _trpo_step_taken(copy.deepcopy(policy), batch,
                                   StepTarget(cost_step, preserve_reward=True, min_kept=kept - 0.02))
    assert info.projected
    np.testing.assert_allclose(below, _full_step(d, fisher), rtol=0, atol=2e-3 * np.abs(below).max())


def _with(target, **changes):
    """``target`` with its protection's fields changed."""
    return target._replace(request=target.request._replace(**changes))


def _slack_step_taken(policy, batch, target, cost_units):
    before = flat_parameters(policy).double().numpy()
    n = before.size
    info = _step(policy, batch, target, PROJECTION_KL, cg_iterations=3 * n, cg_damping=PROJECTION_DAMPING,
                 line_search_steps=10, line_search_backtrack=0.8, cost_units=cost_units)
    return flat_parameters(policy).double().numpy() - before, info


def test_cost_slack_lets_a_protected_cost_rise_by_its_allowance_as_slsqp_finds():
    """``cost_slack``: the cost-1 step keeps the reward and lets cost 2 rise by at most s / units to first order;
    the step is argmax -g_c1 . x s.t. g_r . x >= 0, g_c2 . x <= s / units, 0.5 x^T F x <= delta, solved by SLSQP."""
    from scipy.optimize import minimize

    policy, batch, fisher, (g_r, g_c1, g_c2) = _projection_problem()
    cost_step = np.array([0.0, -1.0, 0.0])
    cone, _ = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(cost_step, preserve_reward=True,
                                                                        preserve_costs=(1,)))
    reward_only, _ = _trpo_step_taken(copy.deepcopy(policy), batch, StepTarget(cost_step, preserve_reward=True))
    rise = g_c2 @ reward_only
    assert rise > 0 and abs(g_c2 @ cone) < 1e-3 * rise  # the cone keeps cost 2; protecting the reward alone does not
    units = np.array([1.0, 4.0])
    slack = 0.5 * rise * units[1]  # half of the rise the reward-only step would take: the constraint binds
    step, info = _slack_step_taken(copy.deepcopy(policy), batch,
                                   StepTarget(cost_step, preserve_reward=True, preserve_costs=(1,),
                                              cost_slack=(slack,)), units)
    radius = math.sqrt(2 * PROJECTION_KL)  # x = radius y, y^T F y <= 1
    rows = np.stack([g_r, -g_c2])
    bounds = np.array([0.0, -0.5 * rise / radius])
    solution = minimize(lambda y: g_c1 @ y, cone / radius, jac=lambda y: g_c1, method="SLSQP",
                        constraints=[{"type": "ineq", "fun": lambda y: rows @ y - bounds, "jac": lambda y: rows},
                                     {"type": "ineq", "fun": lambda y: 1 - y @ fisher @ y,
                                      "jac": lambda y: -2 * fisher @ y}],
                        options={"ftol": 1e-15, "maxiter": 1000})
    assert solution.success
    expected = radius * solution.x
    assert info.projected and info.step_fraction == 1.0
    np.testing.assert_allclose(step, expected, rtol=0, atol=2e-3 * np.abs(step).max())
    np.testing.assert_allclose(g_c2 @ step, 0.5 * rise, rtol=2e-3)  # uses exactly its allowance
    assert -g_c1 @ step > -g_c1 @ cone  # and lowers cost 1 further than the cone's step


def test_zero_cost_slack_is_the_cone_projection():
    """A zero slack is the cone (the projection path); a tiny positive one, solved as CPO's problem, gives the
    same step: the two paths agree where they meet."""
    policy, batch, _, _ = _projection_problem()
    target = StepTarget(np.array([0.0, -1.0, 0.0]), preserve_reward=True, preserve_costs=(1,))
    cone, _ = _trpo_step_taken(copy.deepcopy(policy), batch, target)
    zero, _ = _slack_step_taken(copy.deepcopy(policy), batch, _with(target, cost_slack=(0.0,)), np.ones(2))
    assert np.array_equal(zero, cone)
    tiny, info = _slack_step_taken(copy.deepcopy(policy), batch, _with(target, cost_slack=(1e-12,)), np.ones(2))
    assert info.projected
    np.testing.assert_allclose(tiny, cone, rtol=0, atol=2e-3 * np.abs(cone).max())


def test_correction_shortens_a_cost_step_to_its_first_order_fall():
    """``correction`` (i, m): the cost-1 step is the same direction shortened until J_1's first-order fall,
    units_1 x (-g_c1) . x, is m; a step that falls less than m anyway is left whole, bit for bit."""
    policy, batch, _, (_, g_c1, _) = _projection_problem()
    target = StepTarget(np.array([0.0, -1.0, 0.0]), preserve_reward=True)
    units = np.array([3.0, 1.0])
    whole, _ = _trpo_step_taken(copy.deepcopy(policy), batch, target)
    fall = units[0] * (-g_c1 @ whole)
    assert fall > 0
    short, info = _slack_step_taken(copy.deepcopy(policy), batch, _with(target, correction=(0, 0.25 * fall)), units)
    assert info.step_fraction == 1.0
    np.testing.assert_allclose(short, 0.25 * whole, rtol=0, atol=1e-3 * np.abs(whole).max())
    np.testing.assert_allclose(units[0] * (-g_c1 @ short), 0.25 * fall, rtol=2e-3)
    kept, _ = _slack_step_taken(copy.deepcopy(policy), batch, _with(target, correction=(0, 2 * fall)), units)
    assert np.array_equal(kept, whole)
