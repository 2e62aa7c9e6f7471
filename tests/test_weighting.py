"""The weighting rules on their own: CRPO's choice of target (Algorithm 1, lines 5-10), w_out's
reservoir sampling, and PDO's projected dual ascent."""

import numpy as np
import pytest

from algos.core import RewardOnly
from algos.crpo import CRPOWeighting, choose_constraint
from algos.pdo import PDOWeighting, dual_ascent
from algos.variants.crpo_projected import ProtectedCRPOWeighting

LIMITS = np.array([30.0, 10.0])


def rng(seed=0):
    return np.random.default_rng(seed)


def protected_rule(cost_names, limits, eta, rule, rectification, band=None, slack=0.0, correction=None):
    """CRPO's rule with the variant's protection (algos.variants.crpo_projected) composed onto it."""
    return ProtectedCRPOWeighting(CRPOWeighting(cost_names, limits, eta, rule), rectification, band, slack, correction)


@pytest.mark.parametrize("rule", ["max", "first", "random"])
def test_crpo_takes_reward_step_when_all_constraints_hold(rule):
    assert choose_constraint(np.array([12.0, 3.0]), LIMITS, 0.5, rule, rng()) is None


@pytest.mark.parametrize("rule", ["max", "first", "random"])
def test_crpo_treats_violations_within_eta_as_satisfied(rule):
    # 30.4 and 10.5 are above the limits but within d + eta (line 5 uses <=).
    assert choose_constraint(np.array([30.4, 10.5]), LIMITS, 0.5, rule, rng()) is None
    assert choose_constraint(np.array([30.6, 10.0]), LIMITS, 0.5, rule, rng()) == 0


@pytest.mark.parametrize("rule", ["max", "first", "random"])
def test_crpo_lowers_the_only_violated_constraint(rule):
    assert choose_constraint(np.array([5.0, 11.0]), LIMITS, 0.5, rule, rng()) == 1


def test_crpo_rules_with_several_violated_constraints():
    estimates = np.array([32.0, 20.0, 1.0])  # excess 2, 10 over (30, 10); the third holds
    limits = np.array([30.0, 10.0, 5.0])
    assert choose_constraint(estimates, limits, 0.5, "max", rng()) == 1
    assert choose_constraint(estimates, limits, 0.5, "first", rng()) == 0
    picks = {choose_constraint(estimates, limits, 0.5, "random", rng(s)) for s in range(50)}
    assert picks == {0, 1}  # only violated constraints, both of them


def test_crpo_weighting_steps_and_labels():
    weighting = CRPOWeighting(("zone", "angle"), LIMITS, eta=0.5, rule="max")
    reward = weighting.target(np.array([10.0, 2.0]), rng())
    assert reward.label == "reward" and reward.weights.tolist() == [1.0, 0.0, 0.0]
    assert reward.keep_as_output and weighting.n0_size == 1  # the first member of N_0 is always kept
    cost = weighting.target(np.array([10.0, 25.0]), rng())
    assert cost.label == "angle" and cost.weights.tolist() == [0.0, 0.0, -1.0]
    assert cost.request is None and not cost.keep_as_output and weighting.n0_size == 1
    assert weighting.columns() == {"crpo_target": "angle"}
    assert reward.request is None and cost.request is None  # plain: Algorithm 1, nothing projected
    projected = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected")
    assert projected.target(np.array([40.0, 0.0]), rng()).request.preserve_reward


def test_crpo_projected_protects_the_reward_and_the_costs_near_their_limits():
    """rectification='projected': a cost step keeps the reward and the other costs with J_j > d_j - eta; a reward
    step (every J_i <= d_i + eta) keeps the costs with J_i > d_i - eta; costs further below are free to move."""
    weighting = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected")
    both_violated = weighting.target(np.array([36.0, 11.0]), rng())  # excess 6 and 1: zone step
    assert both_violated.label == "zone" and both_violated.request.preserve_reward
    assert both_violated.request.preserve_costs == (1,)  # the angle is above its limit: do not raise it
    assert weighting.target(np.array([36.0, 9.6]), rng()).request.preserve_costs == (1,)  # within eta below d
    zone_only = weighting.target(np.array([36.0, 9.5]), rng())  # exactly d - eta: free
    assert zone_only.request.preserve_reward and zone_only.request.preserve_costs == ()
    within_eta = weighting.target(np.array([30.3, 4.0]), rng())  # zone above d but within d + eta
    assert within_eta.label == "reward" and not within_eta.request.preserve_reward
    assert within_eta.request.preserve_costs == (0,)
    assert weighting.target(np.array([29.7, 10.4]), rng()).request.preserve_costs == (0, 1)
    assert weighting.target(np.array([29.0, 9.0]), rng()).request.preserve_costs == ()


def test_crpo_projection_band_sets_which_costs_are_protected():
    """projection_band b protects the costs with J_i > d_i - b (the stepped one excepted); the choice of the
    step stays Algorithm 1's (eta); unset, b = eta."""
    wide = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected", band=10.0)
    reward = wide.target(np.array([25.0, 0.0]), rng())  # zone 5 below its limit; angle 10 below: d - b
    assert reward.label == "reward" and reward.request.preserve_costs == (0,)
    assert wide.target(np.array([25.0, 0.5]), rng()).request.preserve_costs == (0, 1)
    assert wide.target(np.array([20.0, 0.0]), rng()).request.preserve_costs == ()  # exactly d - b: free
    zone = wide.target(np.array([31.0, 0.5]), rng())
    assert zone.label == "zone" and zone.request.preserve_reward and zone.request.preserve_costs == (1,)
    assert wide.target(np.array([30.4, 9.0]), rng()).label == "reward"  # within eta: still a reward step
    unset = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected", band=None)
    assert unset.target(np.array([29.7, 9.0]), rng()).request.preserve_costs == (0,)
    assert unset.target(np.array([29.0, 9.0]), rng()).request.preserve_costs == ()


def test_crpo_projection_slack_gives_each_protected_cost_its_room_below_the_limit():
    """projection_slack s: each protected cost may rise by s (d_i - J_i), 0 at or above its limit; unset, no slack
    (the cone)."""
    slack = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected", band=10.0, slack=0.5)
    reward = slack.target(np.array([25.0, 4.0]), rng())
    assert reward.request.preserve_costs == (0, 1) and reward.request.cost_slack == (2.5, 3.0)
    zone = slack.target(np.array([31.0, 10.2]), rng())  # the angle above its limit: no room
    assert zone.label == "zone" and zone.request.preserve_costs == (1,) and zone.request.cost_slack == (0.0,)
    cone = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected", band=10.0)
    assert cone.target(np.array([25.0, 4.0]), rng()).request.cost_slack == ()


def test_crpo_cost_step_correction_asks_for_a_multiple_of_the_excess():
    """cost_step_correction k: a cost step on J_i may lower it by k (J_i - d_i); a reward step has no correction."""
    weighting = protected_rule(("zone", "angle"), LIMITS, 0.5, "max", "projected", correction=2.0)
    zone = weighting.target(np.array([31.5, 4.0]), rng())
    assert zone.label == "zone" and zone.request.correction == (0, 3.0)
    assert weighting.target(np.array([29.0, 4.0]), rng()).request.correction is None


def test_crpo_output_policy_is_uniform_over_n0():
    """Reservoir sampling: over many runs of 8 reward steps, each is kept as w_out about 1/8 of the time."""
    counts = np.zeros(8)
    runs = 8000
    for run in range(runs):
        weighting = CRPOWeighting(("c",), np.array([1.0]), 0.0, "max")
        generator = rng(run)
        kept = None
        for t in range(8):
            if weighting.target(np.array([0.0]), generator).keep_as_output:
                kept = t
        counts[kept] += 1
    expected = runs / 8
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 24.3  # 7 degrees of freedom, p = 0.001


def test_pdo_dual_ascent_is_projected_onto_nonnegative_multipliers():
    lambdas = np.array([0.0, 0.3])
    # zone 20 (limit 30, satisfied): 0 + 0.01 * (-10) = -0.1 -> projected to 0;
    # angle 15 (limit 10): 0.3 + 0.01 * 5 = 0.35.
    np.testing.assert_allclose(dual_ascent(lambdas, np.array([20.0, 15.0]), LIMITS, 0.01), [0.0, 0.35])
    # A multiplier shrinks when its constraint holds, but not below 0.
    np.testing.assert_allclose(dual_ascent(np.array([0.05, 0.05]), np.array([25.0, 9.0]), LIMITS, 0.01),
                               [0.0, 0.04])


def test_pdo_weighting_follows_lagrangian_advantage():
    weighting = PDOWeighting(("zone", "angle"), LIMITS, dual_lr=0.1)
    first = weighting.target(np.array([40.0, 5.0]), rng())  # lambda = (1.0, 0)
    np.testing.assert_allclose(weighting.lambdas, [1.0, 0.0])
    np.testing.assert_allclose(first.weights, np.array([1.0, -1.0, 0.0]) / 2.0)
    assert weighting.columns() == {"lambda_zone": 1.0, "lambda_angle": 0.0}
    state = weighting.state_dict()
    restored = PDOWeighting(("zone", "angle"), LIMITS, dual_lr=0.1)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored.lambdas, weighting.lambdas)


def test_trpo_rule_always_follows_the_reward():
    target = RewardOnly(2).target(np.array([1e6, 1e6]), rng())
    assert target.weights.tolist() == [1.0, 0.0, 0.0] and not target.keep_as_output
