"""Tests of the tabular CMDP testbed (algos.tabular) and the ``safe-suite theory`` subcommand.

Every number is checked against a computation that does not go through the code under test: brute force
over deterministic policies, a CMDP solved by hand, Monte Carlo rollouts, finite differences and an
explicit Fisher matrix, or one NPG step written out from the paper's eq. 11.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import pytest

from algos.tabular import (
    InfeasibleConstraintsError,
    TabularCMDP,
    crpo_npg,
    primal_dual_npg,
    random_cmdp,
    softmax_policy,
    td0_q_values,
    theorem1_step_size,
    theorem1_tolerance,
)


# --------------------------------------------------------------------------------------------------
# Independent helpers (no TabularCMDP methods inside)
def values_by_matrix_inverse(transitions, signal, policy, initial, gamma) -> float:
    """J = xi^T (I - gamma P_pi)^-1 r_pi, with an explicit inverse, for one (S, A) signal."""
    chain = np.einsum("sa,sat->st", policy, transitions)
    expected_signal = (policy * signal).sum(axis=1)
    return float(initial @ np.linalg.inv(np.eye(len(initial)) - gamma * chain) @ expected_signal)


def deterministic_policies(num_states: int, num_actions: int):
    for choice in itertools.product(range(num_actions), repeat=num_states):
        yield np.eye(num_actions)[list(choice)]


def small_random_arrays(seed: int, num_states: int = 3, num_actions: int = 2, num_constraints: int = 1):
    rng = np.random.default_rng(seed)
    transitions = rng.dirichlet(np.ones(num_states), size=(num_states, num_actions))
    rewards = rng.uniform(size=(num_states, num_actions))
    costs = rng.uniform(size=(num_constraints, num_states, num_actions))
    initial = rng.dirichlet(np.ones(num_states))
    return transitions, rewards, costs, initial


def hand_solvable_cmdp(limit: float) -> TabularCMDP:
    """Two states, two actions, gamma = 1/2; every action moves to state 0 or 1 with probability 1/2, so
    the state occupancy does not depend on the policy: from xi = (1, 0),
    occupancy = xi + gamma/(1-gamma) (1/2, 1/2) = (1.5, 0.5).
    Action 0 ("wait") earns nothing and costs nothing. Action 1 ("work") earns 1 in either state and
    costs 1 in state 0, 2 in state 1. Working in state 0 buys reward at cost 1 per unit, in state 1
    at cost 2 per unit, so the optimum spends the budget in state 0 first (a fractional knapsack):
    for limit <= 1.5, pi*(work | 0) = limit / 1.5, pi*(work | 1) = 0, J0* = limit, lambda* = 1."""
    transitions = np.full((2, 2, 2), 0.5)
    rewards = np.array([[0.0, 1.0], [0.0, 1.0]])
    costs = np.array([[[0.0, 1.0], [0.0, 2.0]]])
    return TabularCMDP(transitions, rewards, costs, [limit], [1.0, 0.0], 0.5)


# --------------------------------------------------------------------------------------------------
# The LP optimum
def test_lp_optimum_equals_brute_force_over_deterministic_policies_without_constraints():
    transitions, rewards, costs, initial = small_random_arrays(seed=1, num_states=4, num_actions=3)
    cmdp = TabularCMDP(transitions, rewards, np.zeros((0, 4, 3)), [], initial, 0.8)
    brute_force = max(values_by_matrix_inverse(transitions, rewards, pi, initial, 0.8)
                      for pi in deterministic_policies(4, 3))
    optimum, policy = cmdp.solve_lp()
    assert optimum == pytest.approx(brute_force, abs=1e-8)
    assert cmdp.evaluate(policy)[0] == pytest.approx(brute_force, abs=1e-8)


def test_lp_optimum_equals_brute_force_when_the_constraint_does_not_bind():
    transitions, rewards, costs, initial = small_random_arrays(seed=2, num_states=4, num_actions=3)
    loose_limit = [costs.max() / (1 - 0.8) + 1.0]  # above every policy's J_1
    cmdp = TabularCMDP(transitions, rewards, costs, loose_limit, initial, 0.8)
    brute_force = max(values_by_matrix_inverse(transitions, rewards, pi, initial, 0.8)
                      for pi in deterministic_policies(4, 3))
    optimum = cmdp.solve_lp_with_multipliers()
    assert optimum.reward_value == pytest.approx(brute_force, abs=1e-8)
    assert optimum.multipliers == pytest.approx([0.0], abs=1e-9)


def test_lp_solves_the_hand_solvable_two_state_cmdp():
    cmdp = hand_solvable_cmdp(limit=1.2)
    optimum = cmdp.solve_lp_with_multipliers()
    assert optimum.reward_value == pytest.approx(1.2, abs=1e-9)
    np.testing.assert_allclose(optimum.policy, [[0.2, 0.8], [1.0, 0.0]], atol=1e-9)
    assert optimum.multipliers == pytest.approx([1.0], abs=1e-9)
    np.testing.assert_allclose(optimum.occupancy.sum(axis=1), [1.5, 0.5], atol=1e-9)
    reward, (cost,) = cmdp.evaluate(optimum.policy)
    assert (reward, cost) == (pytest.approx(1.2), pytest.approx(1.2))


def test_lp_on_the_two_state_cmdp_works_everywhere_when_the_limit_is_loose():
    # Working everywhere costs 1.5 * 1 + 0.5 * 2 = 2.5 and earns 2: a limit of 3 does not bind.
    optimum, policy = hand_solvable_cmdp(limit=3.0).solve_lp()
    assert optimum == pytest.approx(2.0, abs=1e-9)
    np.testing.assert_allclose(policy, [[0.0, 1.0], [0.0, 1.0]], atol=1e-9)


def test_lp_raises_a_clear_error_when_the_limits_cannot_be_met():
    cmdp = TabularCMDP(np.full((2, 2, 2), 0.5), np.zeros((2, 2)), np.ones((1, 2, 2)), [1.0], [0.5, 0.5], 0.5)
    # Every policy has J_1 = 1 / (1 - 0.5) = 2 > 1.
    with pytest.raises(InfeasibleConstraintsError, match="cannot all be met"):
        cmdp.solve_lp()


# --------------------------------------------------------------------------------------------------
# Exact evaluation
def test_exact_evaluation_matches_monte_carlo_rollouts():
    transitions, rewards, costs, initial = small_random_arrays(seed=3, num_states=4, num_actions=2,
                                                               num_constraints=2)
    gamma, horizon, episodes = 0.8, 80, 40_000  # gamma^80 < 2e-8: truncation is negligible
    cmdp = TabularCMDP(transitions, rewards, costs, [1.0, 1.0], initial, gamma)
    policy = softmax_policy(np.random.default_rng(4).normal(size=(4, 2)))
    rng = np.random.default_rng(5)
    signals = np.concatenate([rewards[None], costs])
    states = rng.choice(4, size=episodes, p=initial)
    returns = np.zeros((3, episodes))
    for t in range(horizon):
        actions = (rng.random(episodes)[:, None] > np.cumsum(policy[states], axis=1)).sum(axis=1)
        returns += gamma ** t * signals[:, states, actions]
        next_cdf = np.cumsum(transitions[states, actions], axis=1)
        states = np.minimum((rng.random(episodes)[:, None] > next_cdf).sum(axis=1), 3)
    monte_carlo = returns.mean(axis=1)
    standard_error = returns.std(axis=1) / np.sqrt(episodes)
    reward, costs_value = cmdp.evaluate(policy)
    exact = np.concatenate([[reward], costs_value])
    assert np.all(np.abs(exact - monte_carlo) < 4 * standard_error), (exact, monte_carlo, standard_error)


def test_q_values_satisfy_the_bellman_equation_and_occupancy_gives_the_same_values():
    cmdp = random_cmdp(num_states=5, num_actions=3, num_constraints=2, seed=7)
    policy = softmax_policy(np.random.default_rng(8).normal(size=(5, 3)))
    q = cmdp.q_values(policy)
    v = (q * policy).sum(axis=2)
    # Q_i(s,a) = c_i(s,a) + gamma sum_s' P(s'|s,a) sum_a' pi(a'|s') Q_i(s',a'), written out with loops
    for i, s, a in itertools.product(range(3), range(5), range(3)):
        signal = cmdp.rewards[s, a] if i == 0 else cmdp.costs[i - 1, s, a]
        assert q[i, s, a] == pytest.approx(signal + cmdp.gamma * cmdp.transitions[s, a] @ v[i], abs=1e-10)
    occupancy = cmdp.occupancy_measure(policy)
    reward, costs = cmdp.evaluate(policy)
    assert occupancy.sum() == pytest.approx(1 / (1 - cmdp.gamma))
    assert (occupancy * cmdp.rewards).sum() == pytest.approx(reward)
    np.testing.assert_allclose((occupancy * cmdp.costs).sum(axis=(1, 2)), costs)


def test_td0_converges_to_the_exact_q_values_of_a_fixed_policy():
    transitions, rewards, costs, initial = small_random_arrays(seed=9, num_states=3, num_actions=2)
    cmdp = TabularCMDP(transitions, rewards, costs, [1.0], initial, 0.5)
    policy = softmax_policy(np.random.default_rng(10).normal(size=(3, 2)))
    estimate = td0_q_values(cmdp, policy, 30_000, np.random.default_rng(11), step=1.0, decay=0.6)
    np.testing.assert_allclose(estimate, cmdp.q_values(policy), atol=0.05)


# --------------------------------------------------------------------------------------------------
# The NPG step and CRPO's choice of direction (Algorithm 1, eq. 11)
def test_q_over_one_minus_gamma_is_the_natural_gradient_of_the_softmax_policy():
    """Delta = F^+ grad J with grad J by finite differences and F = E_nu[phi phi^T] built explicitly
    equals Q / (1 - gamma) up to a per-state constant (which leaves the softmax policy unchanged)."""
    cmdp = random_cmdp(num_states=3, num_actions=2, num_constraints=1, gamma=0.7, seed=12)
    logits = np.random.default_rng(13).normal(size=(3, 2))
    policy = softmax_policy(logits)

    def reward_value(w):
        return values_by_matrix_inverse(cmdp.transitions, cmdp.rewards, softmax_policy(w.reshape(3, 2)),
                                        cmdp.initial, cmdp.gamma)

    gradient = np.array([(reward_value(logits.ravel() + 1e-6 * e) - reward_value(logits.ravel() - 1e-6 * e))
                         / 2e-6 for e in np.eye(6)])
    visitation = (1 - cmdp.gamma) * cmdp.occupancy_measure(policy)  # nu_pi(s, a), sums to 1
    fisher = np.zeros((6, 6))
    for s, a in itertools.product(range(3), range(2)):
        score = np.zeros((3, 2))
        score[s] = -policy[s]
        score[s, a] += 1.0  # d log pi(a|s) / d w(s, .) = e_a - pi(.|s)
        fisher += visitation[s, a] * np.outer(score.ravel(), score.ravel())
    natural_gradient = (np.linalg.pinv(fisher) @ gradient).reshape(3, 2)
    difference = natural_gradient - cmdp.q_values(policy)[0] / (1 - cmdp.gamma)
    np.testing.assert_allclose(difference - difference.mean(axis=1, keepdims=True), 0.0, atol=1e-5)


def test_crpo_descends_the_cost_when_its_limit_is_violated():
    transitions, rewards, costs, initial = small_random_arrays(seed=14, num_states=3, num_actions=2)
    # Uniform policy's J_1 is above this limit (costs are > 0 and J_1 ~ E[c] / (1 - gamma)).
    cmdp = TabularCMDP(transitions, rewards, costs, [0.0], initial, 0.9)
    alpha = 0.01
    result = crpo_npg(cmdp, iterations=2, step_size=alpha, tolerance=0.1)
    uniform = np.full((3, 2), 0.5)
    assert result.targets[0] == 1 and not result.in_n0[0]
    expected_next = softmax_policy(-alpha * cmdp.q_values(uniform)[1] / (1 - 0.9))  # eq. 11, line 10
    np.testing.assert_allclose(result.policies[1], expected_next, atol=1e-12)
    assert result.cost_values[1, 0] < result.cost_values[0, 0]


def test_crpo_ascends_the_reward_when_every_limit_is_met():
    transitions, rewards, costs, initial = small_random_arrays(seed=15, num_states=3, num_actions=2)
    cmdp = TabularCMDP(transitions, rewards, costs, [100.0], initial, 0.9)
    alpha = 0.01
    result = crpo_npg(cmdp, iterations=2, step_size=alpha, tolerance=0.0)
    assert result.targets[0] == 0 and result.in_n0[0]
    expected_next = softmax_policy(alpha * cmdp.q_values(np.full((3, 2), 0.5))[0] / (1 - 0.9))  # line 7
    np.testing.assert_allclose(result.policies[1], expected_next, atol=1e-12)
    assert result.reward_values[1] > result.reward_values[0]


def test_crpo_tolerance_lets_a_slightly_violating_iterate_take_a_reward_step():
    transitions, rewards, costs, initial = small_random_arrays(seed=16, num_states=3, num_actions=2)
    uniform_cost = TabularCMDP(transitions, rewards, costs, [0.0], initial, 0.9).evaluate(np.full((3, 2), 0.5))[1]
    cmdp = TabularCMDP(transitions, rewards, costs, uniform_cost - 0.05, initial, 0.9)
    assert crpo_npg(cmdp, iterations=1, step_size=0.01, tolerance=0.1).targets[0] == 0  # J_1 <= d + eta
    assert crpo_npg(cmdp, iterations=1, step_size=0.01, tolerance=0.01).targets[0] == 1  # J_1 > d + eta


def test_crpo_most_violated_rule_picks_the_constraint_with_the_largest_excess():
    transitions, rewards, costs, initial = small_random_arrays(seed=17, num_states=3, num_actions=2,
                                                               num_constraints=2)
    probe = TabularCMDP(transitions, rewards, costs, [0.0, 0.0], initial, 0.9)
    _, uniform_costs = probe.evaluate(np.full((3, 2), 0.5))
    cmdp = TabularCMDP(transitions, rewards, costs, uniform_costs - [0.1, 0.5], initial, 0.9)
    assert crpo_npg(cmdp, iterations=1, tolerance=0.0).targets[0] == 2
    assert crpo_npg(cmdp, iterations=1, tolerance=0.0, violation_rule="first").targets[0] == 1


def test_output_policy_is_an_iterate_of_n0_and_runs_are_deterministic_given_the_seed():
    cmdp = random_cmdp(seed=3)
    first, second = crpo_npg(cmdp, 300, seed=5), crpo_npg(cmdp, 300, seed=5)
    assert first.in_n0[first.output_index]
    np.testing.assert_array_equal(first.output_policy, first.policies[first.output_index])
    np.testing.assert_array_equal(first.policies, second.policies)
    assert first.output_index == second.output_index
    reward_mean, cost_mean = first.n0_mean_values()
    assert reward_mean == pytest.approx(first.reward_values[first.in_n0].mean())
    assert first.policies.shape == (300, 8, 3) and first.cost_values.shape == (300, 2)


# --------------------------------------------------------------------------------------------------
# Random CMDPs and convergence
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_cmdp_limits_are_jointly_feasible_and_violated_by_the_unconstrained_optimum(seed):
    cmdp = random_cmdp(seed=seed)
    assert cmdp.slater_slack() > 0
    _, reward_optimal = cmdp.unconstrained_optimum()
    _, costs_of_reward_optimum = cmdp.evaluate(reward_optimal)
    assert np.all(costs_of_reward_optimum > cmdp.limits)
    assert np.all(cmdp.solve_lp_with_multipliers().multipliers > 0)  # every constraint binds
    # The LP optimum is feasible and no better than the unconstrained optimum.
    optimum, policy = cmdp.solve_lp()
    assert np.all(cmdp.evaluate(policy)[1] <= cmdp.limits + 1e-7)
    assert optimum < cmdp.unconstrained_optimum()[0]


def test_crpo_npg_at_t_1000_is_near_the_lp_optimum_and_violates_by_at_most_eta():
    cmdp = random_cmdp(seed=0)
    optimum, _ = cmdp.solve_lp()
    result = crpo_npg(cmdp, 1000)
    reward, costs = result.n0_mean_values()
    assert result.tolerance == pytest.approx(theorem1_tolerance(cmdp, 1000))
    assert abs(optimum - reward) / optimum < 0.03
    # With exact Q every N_0 iterate has J_i <= d_i + eta, so their mean does too.
    assert np.all(costs <= cmdp.limits + result.tolerance + 1e-12)


def test_crpo_npg_error_shrinks_from_t_100_to_t_1000():
    cmdp = random_cmdp(seed=1)
    optimum, _ = cmdp.solve_lp()
    errors = []
    for iterations in (100, 1000):
        reward, costs = crpo_npg(cmdp, iterations).n0_mean_values()
        errors.append(max(abs(optimum - reward) / optimum, np.max(costs - cmdp.limits)))
    assert errors[1] < errors[0] * 10 ** -0.4


def test_primal_dual_average_violation_is_bounded_by_the_final_multiplier_over_beta_t():
    """The projected dual step lambda <- max(0, lambda + beta (J - d)) gives lambda_T >= beta sum_t (J_t - d),
    so the average violation is at most lambda_T / (beta T) (with exact Q, lambda_0 = 0)."""
    cmdp = random_cmdp(seed=0)
    optimum, _ = cmdp.solve_lp()
    result = primal_dual_npg(cmdp, 1000)
    beta = result.dual_step
    assert beta == pytest.approx(10.0 * (1 - cmdp.gamma) / np.sqrt(1000))
    final_multipliers = np.maximum(0.0, result.multipliers[-1] + beta * (result.cost_values[-1] - cmdp.limits))
    average_violation = (result.cost_values - cmdp.limits).mean(axis=0)
    assert np.all(average_violation <= final_multipliers / (beta * 1000) + 1e-12)
    assert np.all(result.multipliers >= 0) and result.multipliers[0] == pytest.approx([0.0, 0.0])
    reward, _ = result.n0_mean_values()
    assert result.in_n0.all() and result.step_size == pytest.approx(theorem1_step_size(cmdp, 1000))
    assert abs(optimum - reward) / optimum < 0.1


def test_crpo_npg_with_td_evaluation_tracks_the_exact_values():
    cmdp = random_cmdp(num_states=3, num_actions=2, num_constraints=1, gamma=0.5, seed=4)
    result = crpo_npg(cmdp, 20, evaluation="td", td_iterations=3000, td_step=1.0)
    # After the warm start settles, the TD estimates of J_1 (line 4) are close to the exact ones.
    assert np.max(np.abs(result.estimated_cost_values[10:] - result.cost_values[10:])) < 0.1


# --------------------------------------------------------------------------------------------------
# Validation
@pytest.mark.parametrize(
    "change, message",
    [
        (dict(transitions=np.full((2, 2, 3), 1 / 3)), "transitions must have shape"),
        (dict(transitions=np.full((2, 2, 2), 0.4)), "transitions must sum to 1"),
        (dict(transitions=np.array([[[1.5, -0.5]] * 2] * 2)), "transitions must be non-negative"),
        (dict(rewards=np.zeros((2, 3))), r"rewards must have shape \(2, 2\)"),
        (dict(rewards=np.array([[0.0, np.nan], [0.0, 0.0]])), "rewards must be finite"),
        (dict(costs=np.zeros((2, 2))), r"costs must have shape \(p, 2, 2\)"),
        (dict(limits=[1.0, 2.0]), r"limits must have shape \(1,\)"),
        (dict(initial=[0.5, 0.6]), "initial must sum to 1"),
        (dict(initial=[1.0, 0.0, 0.0]), r"initial must have shape \(2,\)"),
        (dict(gamma=1.0), "gamma must be a number strictly between 0 and 1"),
        (dict(gamma=0.0), "gamma must be a number strictly between 0 and 1"),
    ],
)
def test_invalid_cmdp_arrays_raise_an_error_naming_the_array(change, message):
    arrays = dict(transitions=np.full((2, 2, 2), 0.5), rewards=np.zeros((2, 2)), costs=np.zeros((1, 2, 2)),
                  limits=[1.0], initial=[1.0, 0.0], gamma=0.9)
    arrays.update(change)
    with pytest.raises(ValueError, match=message):
        TabularCMDP(**arrays)


def test_invalid_policy_and_iterations_raise_clear_errors():
    cmdp = hand_solvable_cmdp(limit=1.0)
    with pytest.raises(ValueError, match=r"policy must have shape \(2, 2\)"):
        cmdp.evaluate(np.ones((3, 2)) / 2)
    with pytest.raises(ValueError, match="policy must sum to 1"):
        cmdp.evaluate(np.ones((2, 2)))
    with pytest.raises(ValueError, match="iterations"):
        crpo_npg(cmdp, 0)
    with pytest.raises(ValueError, match="evaluation must be 'exact' or 'td'"):
        crpo_npg(cmdp, 1, evaluation="sarsa")


def test_cmdp_arrays_are_read_only_copies():
    rewards = np.zeros((2, 2))
    cmdp = TabularCMDP(np.full((2, 2, 2), 0.5), rewards, np.zeros((1, 2, 2)), [1.0], [1.0, 0.0], 0.9)
    rewards[0, 0] = 5.0
    assert cmdp.rewards[0, 0] == 0.0
    with pytest.raises(ValueError):
        cmdp.rewards[0, 0] = 1.0


# --------------------------------------------------------------------------------------------------
# The `safe-suite theory` subcommand
def _theory_parser() -> argparse.ArgumentParser:
    from safe_suite.cli import theory

    parser = argparse.ArgumentParser(prog="safe-suite theory")
    theory.add_arguments(parser)
    return parser


def test_theory_command_prints_the_table_and_writes_figure_and_json(tmp_path, capsys):
    from safe_suite.cli import theory

    args = _theory_parser().parse_args(
        ["--iterations", "50,100", "--cmdps", "2", "--states", "4", "--actions", "2", "--out",
         str(tmp_path), "--json", "--quiet"])
    assert theory.run(args) == 0
    printed = capsys.readouterr().out
    assert "log-log slope" in printed and "CRPO-NPG" in printed and "primal-dual NPG" in printed
    assert (tmp_path / "theory.png").stat().st_size > 0
    numbers = json.loads((tmp_path / "theory.json").read_text())
    assert len(numbers["runs"]) == 2 * 2 * 2
    assert [row["iterations"] for row in numbers["summary"]["crpo"]["rows"]] == [50, 100]


def test_theory_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        _theory_parser().parse_args(["--help"])
    assert exit_info.value.code == 0
    assert "--iterations" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--gamma", "1.5"], ["--iterations", "10,x"], ["--cmdps", "0"],
                                  ["--methods", "crpo,ppo"]])
def test_theory_command_rejects_bad_arguments_with_exit_status_2(argv, tmp_path, capsys):
    from safe_suite.cli import theory

    with pytest.raises(SystemExit) as exit_info:
        theory.run(_theory_parser().parse_args(argv + ["--out", str(tmp_path)]))
    assert exit_info.value.code == 2
    assert "error:" in capsys.readouterr().err
