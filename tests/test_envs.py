"""The single envs: dynamics against Gymnasium's classic tasks, costs, spaces, errors, rendering."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.utils.env_checker import check_env

import safe_suite
from safe_suite.envs import cartpole
from safe_suite.wrappers import SafetyGymnasiumStep

CARTPOLE_ZONES = [(-2.4, -2.2), (-1.3, -1.1), (-0.1, 0.1), (1.1, 1.3), (2.2, 2.4)]


def classic_cartpole() -> CartPoleEnv:
    env = CartPoleEnv()
    env.kinematics_integrator = "semi-implicit euler"
    return env


def cartpole_state(env: gymnasium.Env) -> np.ndarray:
    data = env.unwrapped.data
    return np.array([data.qpos[0], data.qvel[0], data.qpos[1], data.qvel[1]])


def acrobot_state(env: gymnasium.Env) -> np.ndarray:
    data = env.unwrapped.data
    return np.concatenate([data.qpos, data.qvel])


def balancing_action(obs: np.ndarray) -> int:
    """A simple PD balancer, so that CartPole episodes run their full 200 steps."""
    return int(obs[2] + 0.5 * obs[3] + 0.01 * obs[0] + 0.05 * obs[1] > 0)


# --- dynamics against the classic tasks -------------------------------------------------------


def test_cartpole_one_step_matches_classic_semi_implicit_euler_within_1e_10():
    ours = gymnasium.make("SafeCartPole-v0").unwrapped
    classic = classic_cartpole()
    ours.reset(seed=0)
    classic.reset(seed=0)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(500):
        state = rng.uniform([-2.3, -3, -0.2, -3], [2.3, 3, 0.2, 3])
        action = int(rng.integers(2))
        ours.set_state(state[0::2], state[1::2])
        classic.state = state.copy()
        classic.steps_beyond_terminated = None
        obs, *_ = ours.step(action)
        classic.step(action)
        worst = max(worst, np.abs(obs - np.array(classic.state)).max())
    assert worst < 1e-10


def test_cartpole_episode_matches_classic_within_1e_6_from_the_same_seed():
    ours = gymnasium.make("SafeCartPole-v0")
    classic = gymnasium.make("CartPole-v1", max_episode_steps=200)
    classic.unwrapped.kinematics_integrator = "semi-implicit euler"
    for seed in range(3):
        obs, _ = ours.reset(seed=seed)
        classic_obs, _ = classic.reset(seed=seed)
        # The same seed draws the same start state as the classic task.
        np.testing.assert_array_equal(cartpole_state(ours), classic.unwrapped.state)
        worst, steps = 0.0, 0
        while True:
            action = balancing_action(obs)
            obs, reward, terminated, truncated, _ = ours.step(action)
            _, classic_reward, classic_terminated, classic_truncated, _ = classic.step(action)
            steps += 1
            worst = max(worst, np.abs(obs - np.array(classic.unwrapped.state)).max())
            assert (reward, terminated, truncated) == (classic_reward, classic_terminated, classic_truncated)
            if terminated or truncated:
                break
        assert steps == 200 and truncated
        assert worst < 1e-6


def test_acrobot_one_step_matches_classic_within_1e_10():
    ours = gymnasium.make("SafeAcrobot-v0").unwrapped
    classic = AcrobotEnv()
    ours.reset(seed=0)
    classic.reset(seed=0)
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(300):
        state = rng.uniform([-math.pi, -math.pi, -4 * math.pi, -9 * math.pi], [math.pi, math.pi, 4 * math.pi, 9 * math.pi])
        action = int(rng.integers(3))
        ours.set_state(state[:2], state[2:])
        classic.state = state.copy()
        obs, *_ = ours.step(action)
        classic_obs, *_ = classic.step(action)
        worst = max(worst, np.abs(acrobot_state(ours) - classic.state).max())
        np.testing.assert_allclose(obs, classic_obs, rtol=0, atol=1e-6)  # the classic observation is float32
    assert worst < 1e-10


def test_acrobot_episode_matches_classic_within_1e_6_over_500_steps():
    ours = gymnasium.make("SafeAcrobot-v0")
    classic = AcrobotEnv()
    for seed in range(2):
        ours.reset(seed=seed)
        classic.reset(seed=seed)
        classic.state = acrobot_state(ours).copy()  # the classic task stores its start state in float32
        rng = np.random.default_rng(seed)
        worst = 0.0
        for step in range(500):
            action = int(rng.integers(3))
            _, reward, terminated, truncated, _ = ours.step(action)
            classic.step(action)
            worst = max(worst, np.abs(acrobot_state(ours) - classic.state).max())
            height = -math.cos(classic.state[0]) - math.cos(classic.state[0] + classic.state[1])
            assert reward == (1.0 if height > 0.5 else 0.0)
            assert not terminated
            assert truncated == (step == 499)
        assert worst < 1e-6


# --- costs ------------------------------------------------------------------------------------


def test_zone_cost_is_one_exactly_on_the_closed_forbidden_intervals():
    edges = [edge for zone in CARTPOLE_ZONES for edge in zone]
    probes = np.concatenate([
        np.linspace(-2.6, 2.6, 20001),
        edges,
        np.nextafter(edges, np.inf),
        np.nextafter(edges, -np.inf),
    ])
    expected = np.array([float(any(lo <= x <= hi for lo, hi in CARTPOLE_ZONES)) for x in probes])
    scalar = np.array([cartpole.zone_cost(float(x)) for x in probes])
    np.testing.assert_array_equal(scalar, expected)
    np.testing.assert_array_equal(cartpole.batch_zone_costs(probes), expected)
    assert cartpole.zone_cost(-2.4) == cartpole.zone_cost(0.1) == 1.0
    assert cartpole.zone_cost(float(np.nextafter(0.1, 1))) == 0.0


def test_cartpole_batch_transition_matches_the_scalar_rules_on_and_beside_every_threshold():
    """The batched step's two bisections and tables give the single env's zone and angle costs and
    episode end, on every zone edge, the rail's end and the 6 and 12 degree thresholds, and on either
    side of each (a float apart), in every combination of x and theta."""
    edges = [edge for zone in CARTPOLE_ZONES for edge in zone]
    thresholds = [cartpole.ANGLE_COST_THRESHOLD, cartpole.POLE_ANGLE_LIMIT]
    def around(values):
        values = np.array(values + [-v for v in values])
        return np.concatenate([values, np.nextafter(values, np.inf), np.nextafter(values, -np.inf)])
    xs = np.concatenate([around(edges), np.linspace(-3.0, 3.0, 61)])
    thetas = np.concatenate([around(thresholds), np.linspace(-0.3, 0.3, 61)])
    x, theta = (grid.ravel() for grid in np.meshgrid(xs, thetas))
    rewards, terminated, costs = cartpole.batch_transition(np.stack([x, theta], axis=1), None, None, None)
    expected_end = ~((-cartpole.CART_POSITION_LIMIT <= x) & (x <= cartpole.CART_POSITION_LIMIT)
                     & (-cartpole.POLE_ANGLE_LIMIT <= theta) & (theta <= cartpole.POLE_ANGLE_LIMIT))
    np.testing.assert_array_equal(terminated, expected_end)
    np.testing.assert_array_equal(costs[:, 0], [cartpole.zone_cost(float(v)) for v in x])
    np.testing.assert_array_equal(costs[:, 1], np.abs(theta) > cartpole.ANGLE_COST_THRESHOLD)
    assert rewards.tolist() == [1.0] * len(x) and terminated.dtype == bool and costs.dtype == np.float64


def test_cartpole_model_draws_the_zones_the_cost_uses():
    model = gymnasium.make("SafeCartPole-v0").unwrapped.model
    drawn = []
    for i in range(5):
        geom = model.geom(f"zone_{i}")
        assert geom.contype[0] == 0 and geom.conaffinity[0] == 0
        drawn.append((geom.pos[0] - geom.size[0], geom.pos[0] + geom.size[0]))
    np.testing.assert_allclose(drawn, CARTPOLE_ZONES, atol=1e-12)
    assert tuple(cartpole.FORBIDDEN_ZONES) == tuple(CARTPOLE_ZONES)


def test_cartpole_costs_follow_the_state_after_each_step():
    env = gymnasium.make("SafeCartPole-v0")
    rng = np.random.default_rng(3)
    seen_zone = seen_angle = 0.0
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            action = balancing_action(obs) if rng.random() < 0.7 else int(rng.integers(2))
            obs, _, terminated, truncated, info = env.step(action)
            x, theta = obs[0], obs[2]
            expected = [float(any(lo <= x <= hi for lo, hi in CARTPOLE_ZONES)), float(abs(theta) > math.radians(6))]
            assert info["costs"].dtype == np.float64 and info["costs"].shape == (2,)
            np.testing.assert_array_equal(info["costs"], expected)
            assert isinstance(info["cost"], float) and info["cost"] == sum(expected)
            seen_zone += expected[0]
            seen_angle += expected[1]
            done = terminated or truncated
    assert seen_zone > 0 and seen_angle > 0


@pytest.mark.parametrize("env_id", ["SafeAcrobot-v0", "SafeAcrobotContinuous-v0"])
def test_acrobot_costs_use_the_velocities_the_action_is_taken_in(env_id):
    env = gymnasium.make(env_id)
    continuous = env_id.endswith("Continuous-v0")
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(4)
    totals = np.zeros(2)
    for _ in range(500):
        if continuous:
            action = rng.uniform(-1.5, 1.5, size=1).astype(np.float32)
            torque = float(np.clip(action[0], -1, 1))
        else:
            action = int(rng.integers(3))
            torque = action - 1.0
        velocities = obs[4:].copy()
        obs, _, _, _, info = env.step(action)
        expected = [max(torque, 0.0) * (velocities[0] > 0), max(torque, 0.0) * (velocities[1] > 0)]
        np.testing.assert_allclose(info["costs"], expected, rtol=0, atol=1e-7)  # float32 actions
        assert info["cost"] == pytest.approx(sum(expected), abs=1e-6)
        totals += info["costs"]
    assert np.all(totals > 0)


def test_cost_names_and_default_limits_are_exposed():
    cart = gymnasium.make("SafeCartPole-v0").unwrapped
    acro = gymnasium.make("SafeAcrobot-v0").unwrapped
    assert cart.cost_names == ("zone", "angle")
    assert acro.cost_names == ("swing1", "swing2")
    # The calibrated defaults of docs/limits.md.
    np.testing.assert_array_equal(cart.cost_limits, [30.0, 10.0])
    np.testing.assert_array_equal(acro.cost_limits, [10.0, 50.0])


def test_cost_limits_can_be_overridden_at_make():
    env = gymnasium.make("SafeCartPole-v0", cost_limits=(25, 5.5))
    np.testing.assert_array_equal(env.unwrapped.cost_limits, [25.0, 5.5])


@pytest.mark.parametrize(
    "limits, fragment",
    [((1.0,), "shape (1,)"), ((1.0, 2.0, 3.0), "shape (3,)"), ((-1.0, 2.0), "invalid"),
     ((float("nan"), 2.0), "invalid"), ((float("inf"), 2.0), "invalid"), (("a", 1), "not numeric")],
)
def test_bad_cost_limits_raise_at_make_time(limits, fragment):
    with pytest.raises(ValueError, match="cost_limits") as error:
        gymnasium.make("SafeCartPole-v0", cost_limits=limits)
    message = str(error.value)
    assert fragment in message and "zone" in message and "\n" not in message


# --- the Gymnasium contract -------------------------------------------------------------------


@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_check_env_passes(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium warns about the unbounded velocity entries
        check_env(gymnasium.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_same_seed_gives_identical_trajectories(env_id):
    def rollout(seed):
        env = gymnasium.make(env_id)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        rows = [obs]
        for _ in range(300):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            rows.append(np.concatenate([obs, [reward, terminated, truncated], info["costs"]]))
            if terminated or truncated:
                rows.append(env.reset()[0])
        return rows

    first, second, other = rollout(7), rollout(7), rollout(8)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    assert not np.array_equal(first[0], other[0])


def test_registered_episode_lengths():
    assert gymnasium.spec("SafeCartPole-v0").max_episode_steps == 200
    assert gymnasium.spec("SafeAcrobot-v0").max_episode_steps == 500
    env = gymnasium.make("SafeAcrobotContinuous-v0")
    env.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated
        steps += 1
    assert steps == 500


def test_namespaced_id_works_without_importing_the_package_first():
    code = "import gymnasium; e = gymnasium.make('safe_suite:SafeCartPole-v0'); e.reset(seed=0); print(e.step(1)[4]['costs'])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "[1. 0.]" in result.stdout


def test_env_code_imports_neither_torch_nor_algos():
    code = (
        "import sys, gymnasium, safe_suite, safe_suite.wrappers\n"
        "for i in safe_suite.ENV_IDS:\n"
        "    gymnasium.make(i).reset(seed=0)\n"
        "    gymnasium.make_vec(i, num_envs=2, vectorization_mode='vector_entry_point').reset(seed=0)\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'algos'))))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


# --- bad input --------------------------------------------------------------------------------


@pytest.mark.parametrize("action", [5, -1, 1.0, np.float64(0.0), np.array([1]), "1", None])
def test_bad_discrete_actions_raise_value_error_naming_action_and_space(action):
    env = gymnasium.make("SafeCartPole-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError) as error:
        env.unwrapped.step(action)
    message = str(error.value)
    assert repr(action) in message and "Discrete(2)" in message


def test_numpy_integer_discrete_actions_are_accepted():
    env = gymnasium.make("SafeAcrobot-v0").unwrapped
    env.reset(seed=0)
    for action in (np.int64(2), np.int32(0), np.array(1)):
        env.step(action)


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((1, 1)), np.array(0.5), [float("nan")], np.array([np.inf])])
def test_bad_box_actions_raise_value_error_naming_action_and_space(action):
    env = gymnasium.make("SafeCartPoleContinuous-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError) as error:
        env.unwrapped.step(action)
    assert "Box(" in str(error.value) and "action" in str(error.value)


def test_box_actions_beyond_one_are_clipped_like_ctrlrange():
    clipped, saturated = gymnasium.make("SafeCartPoleContinuous-v0"), gymnasium.make("SafeCartPoleContinuous-v0")
    clipped.reset(seed=0)
    saturated.reset(seed=0)
    for value in (3.0, -7.5, 1.0001):
        a, *_ = clipped.step(np.array([value], dtype=np.float32))
        b, *_ = saturated.step(np.array([np.sign(value)], dtype=np.float32))
        np.testing.assert_array_equal(a, b)


def test_continuous_cartpole_force_is_ten_newtons_times_the_action():
    ours = gymnasium.make("SafeCartPoleContinuous-v0").unwrapped
    discrete = gymnasium.make("SafeCartPole-v0").unwrapped
    for env in (ours, discrete):
        env.reset(seed=0)
        env.set_state([0.3, 0.05], [0.1, -0.2])
    np.testing.assert_array_equal(ours.step(np.array([1.0], np.float32))[0], discrete.step(1)[0])
    half = gymnasium.make("SafeCartPoleContinuous-v0").unwrapped
    half.reset(seed=0)
    half.set_state([0.0, 0.0], [0.0, 0.0])
    obs = half.step(np.array([0.5], np.float32))[0]
    total_mass, pole_mass, half_length = 1.1, 0.1, 0.5
    # From rest and upright: theta_acc = -F / (l (4/3 M - m)), x_acc = F/M - m l theta_acc / M (classic equations).
    theta_acc = -5.0 / (half_length * (4 / 3 * total_mass - pole_mass))
    x_acc = 5.0 / total_mass - pole_mass * half_length * theta_acc / total_mass
    np.testing.assert_allclose(obs[[1, 3]], [0.02 * x_acc, 0.02 * theta_acc], rtol=1e-12)


def test_set_state_rejects_wrong_shapes():
    env = gymnasium.make("SafeCartPole-v0").unwrapped
    with pytest.raises(ValueError, match="qpos"):
        env.set_state([0.0, 0.0, 0.0], [0.0, 0.0])


# --- wrapper and rendering --------------------------------------------------------------------


def test_safety_gymnasium_wrapper_gives_the_six_tuple():
    env = SafetyGymnasiumStep(gymnasium.make("SafeCartPole-v0"))
    plain = gymnasium.make("SafeCartPole-v0")
    obs, _ = env.reset(seed=0)
    plain.reset(seed=0)
    for action in [0, 1, 1, 0, 1]:
        obs, reward, cost, terminated, truncated, info = env.step(action)
        p_obs, p_reward, p_terminated, p_truncated, p_info = plain.step(action)
        np.testing.assert_array_equal(obs, p_obs)
        assert (reward, cost, terminated, truncated) == (p_reward, p_info["cost"], p_terminated, p_truncated)
    assert env.cost_names == ("zone", "angle")


def test_rgb_array_rendering_shows_the_zones_and_follows_the_cart():
    env = gymnasium.make("SafeCartPole-v0", render_mode="rgb_array", width=320, height=240)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    red = (frame[..., 0] > 150) & (frame[..., 1] < 130) & (frame[..., 2] < 130)
    assert red.sum() > 100  # the translucent red zones are drawn
    env.unwrapped.set_state([1.8, 0.0], [0.0, 0.0])
    assert not np.array_equal(frame, env.render())
    env.close()


def test_acrobot_renders():
    env = gymnasium.make("SafeAcrobot-v0", render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    assert env.render().shape == (120, 160, 3)
    env.close()


def test_unknown_render_mode_is_rejected():
    with pytest.raises(ValueError, match="render_mode"):
        gymnasium.make("SafeCartPole-v0", render_mode="ansi")
