"""The PID-Lagrangian rule against a hand computation: Algorithm 2 of Stooke et al. (2020) with its
EMA smoothing and derivative delay, written out as a plain Python loop over one scripted sequence."""

import numpy as np
import pytest

from algos.pid import PIDWeighting

LIMITS = np.array([25.0, 10.0])
# Two constraints: the first violated, then satisfied, then violated again (the integral empties and
# refills, the derivative term switches on and off); the second mostly satisfied.
SCRIPT = [(40.0, 5.0), (38.0, 12.0), (30.0, 9.0), (20.0, 8.0), (10.0, 14.0), (5.0, 3.0), (8.0, 2.0),
          (22.0, 11.0), (35.0, 20.0), (45.0, 1.0), (50.0, 0.0), (30.0, 10.0), (26.0, 12.0), (24.0, 9.5),
          (10.0, 30.0), (60.0, 2.0), (25.0, 10.0), (12.0, 4.0), (40.0, 15.0), (33.0, 7.0)]


def hand_pid(costs, limit, kp=0.1, ki=0.01, kd=0.01, delay=10, alpha_p=0.95, alpha_d=0.95, init=0.001):
    """Algorithm 2 with the paper's I (not multiplied by K_I), started so that K_I I_0 = init."""
    integral = init / ki if ki > 0 else 0.0  # with K_I = 0 the integral term is 0 (init must be 0 then)
    proportional = 0.0
    smoothed = []  # the EMA of the cost after each iteration
    lambdas = []
    for t, cost in enumerate(costs):
        error = cost - limit
        integral = max(0.0, integral + error)
        proportional = alpha_p * proportional + (1 - alpha_p) * error
        smoothed.append(alpha_d * (smoothed[-1] if smoothed else 0.0) + (1 - alpha_d) * cost)
        earlier = smoothed[t - delay] if t - delay >= 0 else 0.0  # delayed derivative; 0 before the start
        derivative = max(0.0, smoothed[t] - earlier)
        lambdas.append(max(0.0, kp * proportional + ki * integral + kd * derivative))
    return lambdas


def test_first_multiplier_by_hand_with_omnisafe_defaults():
    # J = 40, d = 25, e = 15: P = 0.05 * 15 = 0.75, K_I I = 0.001 + 0.01 * 15 = 0.151, D = 0.05 * 40 = 2.0
    # lambda = 0.1 * 0.75 + 0.151 + 0.01 * 2.0 = 0.246
    rule = PIDWeighting(("velocity",), np.array([25.0]))
    target = rule.target(np.array([40.0]), np.random.default_rng(0))
    assert rule.lambdas[0] == pytest.approx(0.246, rel=1e-12)
    np.testing.assert_allclose(target.weights, np.array([1.0, -0.246]) / 1.246, rtol=1e-12)
    assert target.label == "lagrangian"


def test_multipliers_follow_the_hand_computed_pid_sequence():
    rule = PIDWeighting(("zone", "angle"), LIMITS)
    got = np.array([rule.update(np.array(step)).copy() for step in SCRIPT])
    for i in range(2):
        expected = hand_pid([step[i] for step in SCRIPT], LIMITS[i])
        np.testing.assert_allclose(got[:, i], expected, rtol=1e-12, atol=1e-15)
    assert (got == 0).any(axis=0).all() and (got > 0).any(axis=0).all()  # both hit the projection at 0, both rise


@pytest.mark.parametrize("gains", [dict(kp=1.0, ki=0.0, kd=0.0), dict(kp=0.0, ki=0.05, kd=0.0),
                                   dict(kp=0.0, ki=1e-9, kd=0.5, delay=3), dict(kp=0.2, ki=0.1, kd=0.3, delay=1,
                                                                                 alpha_p=0.0, alpha_d=0.5)])
def test_each_term_alone_follows_the_hand_computation(gains):
    settings = dict(kp=0.1, ki=0.01, kd=0.01, delay=10, alpha_p=0.95, alpha_d=0.95) | gains
    rule = PIDWeighting(("c",), np.array([25.0]), kp=settings["kp"], ki=settings["ki"], kd=settings["kd"],
                        derivative_delay=settings["delay"], proportional_ema_alpha=settings["alpha_p"],
                        derivative_ema_alpha=settings["alpha_d"], initial_multiplier=settings["ki"] * 0.1)
    got = [float(rule.update(np.array([step[0]]))[0]) for step in SCRIPT]
    expected = hand_pid([step[0] for step in SCRIPT], 25.0, settings["kp"], settings["ki"], settings["kd"],
                        settings["delay"], settings["alpha_p"], settings["alpha_d"], init=settings["ki"] * 0.1)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-15)


def test_state_dict_round_trip_mid_sequence_continues_identically():
    rng = np.random.default_rng(0)
    uninterrupted = PIDWeighting(("zone", "angle"), LIMITS)
    first = PIDWeighting(("zone", "angle"), LIMITS)
    for step in SCRIPT[:13]:  # past the derivative delay, so the history is full
        uninterrupted.target(np.array(step), rng)
        first.target(np.array(step), rng)
    resumed = PIDWeighting(("zone", "angle"), LIMITS)
    resumed.load_state_dict(first.state_dict())
    assert resumed.columns() == uninterrupted.columns()
    for step in SCRIPT[13:]:
        expected = uninterrupted.target(np.array(step), rng)
        got = resumed.target(np.array(step), rng)
        np.testing.assert_array_equal(got.weights, expected.weights)
    assert resumed.state_dict() == uninterrupted.state_dict()


def test_columns_name_each_multiplier():
    rule = PIDWeighting(("zone", "angle"), LIMITS)
    assert rule.columns() == {"lambda_zone": 0.0, "lambda_angle": 0.0}  # 0 before the first update
    rule.target(np.array([40.0, 5.0]), np.random.default_rng(0))
    assert set(rule.columns()) == {"lambda_zone", "lambda_angle"} and rule.columns()["lambda_zone"] > 0


def test_bad_settings_are_refused_with_the_setting_named():
    with pytest.raises(ValueError, match="derivative_delay"):
        PIDWeighting(("c",), np.array([1.0]), derivative_delay=0)
    with pytest.raises(ValueError, match="proportional_ema_alpha"):
        PIDWeighting(("c",), np.array([1.0]), proportional_ema_alpha=1.0)
    with pytest.raises(ValueError, match="kp"):
        PIDWeighting(("c",), np.array([1.0]), kp=-0.1)
