"""The batched vector env against Gymnasium's SyncVectorEnv of N single envs."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import safe_suite
from safe_suite.envs import SafeVectorEnv
from safe_suite.envs.vector import StartDraws

NUM_ENVS = 6
CLASSIC_IDS = tuple(env_id for env_id in safe_suite.ENV_IDS if "Velocity" not in env_id)
"""CartPole and Acrobot (two costs each); the velocity robots are checked in test_velocity.py."""


def make_pair(env_id: str, mode: AutoresetMode):
    batched = gymnasium.make_vec(
        env_id, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point", autoreset_mode=mode
    )
    sync = gymnasium.make_vec(
        env_id, num_envs=NUM_ENVS, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}
    )
    return batched, sync


def random_actions(space: gymnasium.Space, steps: int, seed: int) -> list:
    space.seed(seed)
    return [space.sample() for _ in range(steps)]


@pytest.mark.parametrize("env_id", CLASSIC_IDS)
def test_batched_env_is_identical_to_sync_vector_env_of_single_envs_next_step(env_id):
    batched, sync = make_pair(env_id, AutoresetMode.NEXT_STEP)
    assert batched.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    obs_b, _ = batched.reset(seed=11)
    obs_s, _ = sync.reset(seed=11)
    np.testing.assert_array_equal(obs_b, obs_s)
    ended = 0
    # Acrobot truncates at 500 steps: 520 steps cover an autoreset there; CartPole ends often.
    for actions in random_actions(batched.action_space, 520, seed=5):
        obs_b, rew_b, term_b, trunc_b, info_b = batched.step(actions)
        obs_s, rew_s, term_s, trunc_s, info_s = sync.step(actions)
        np.testing.assert_array_equal(obs_b, obs_s)
        np.testing.assert_array_equal(rew_b, rew_s)
        np.testing.assert_array_equal(term_b, term_s)
        np.testing.assert_array_equal(trunc_b, trunc_s)
        assert info_b["costs"].shape == (NUM_ENVS, 2) and info_b["costs"].dtype == np.float64
        # A step where every sub-env restarts carries no costs key in SyncVectorEnv's info.
        np.testing.assert_array_equal(info_b["costs"], info_s.get("costs", np.zeros((NUM_ENVS, 2))))
        np.testing.assert_array_equal(info_b["cost"], info_s.get("cost", np.zeros(NUM_ENVS)))
        ended += int(np.sum(term_b | trunc_b))
    assert ended >= NUM_ENVS


@pytest.mark.parametrize("env_id", ["SafeCartPole-v0", "SafeAcrobotContinuous-v0"])
def test_batched_env_is_identical_to_sync_vector_env_same_step(env_id):
    batched, sync = make_pair(env_id, AutoresetMode.SAME_STEP)
    assert batched.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    batched.reset(seed=3)
    sync.reset(seed=3)
    finals = 0
    for actions in random_actions(batched.action_space, 510, seed=6):
        obs_b, rew_b, term_b, trunc_b, info_b = batched.step(actions)
        obs_s, rew_s, term_s, trunc_s, info_s = sync.step(actions)
        np.testing.assert_array_equal(obs_b, obs_s)
        np.testing.assert_array_equal(rew_b, rew_s)
        np.testing.assert_array_equal(term_b | trunc_b, term_s | trunc_s)
        # Our info["costs"] is always the step's costs; SyncVectorEnv moves those of the sub-envs
        # that ended (and were reset) in this step under info["final_info"].
        mask = info_s.get("_final_obs", np.zeros(NUM_ENVS, bool))
        sync_costs = info_s.get("costs", np.zeros((NUM_ENVS, 2))).copy()
        if mask.any():
            sync_costs[mask] = info_s["final_info"]["costs"][mask]
        np.testing.assert_array_equal(info_b["costs"], sync_costs)
        np.testing.assert_array_equal(info_b["_final_obs"], mask)
        for i in np.flatnonzero(mask):
            np.testing.assert_array_equal(info_b["final_obs"][i], info_s["final_obs"][i])
            finals += 1
    assert finals >= NUM_ENVS


def test_start_draws_across_blocks_and_unseeded_resets_match_single_envs():
    """The batched env draws start states a block of resets at a time (``StartDraws``): past
    several blocks, and after a ``reset()`` without a seed (the generators go on), every sub-env
    still starts each episode where a single env seeded ``seed + i`` would."""
    batched, sync = make_pair("SafeCartPole-v0", AutoresetMode.NEXT_STEP)
    episodes = 0
    for seed in (21, None):
        np.testing.assert_array_equal(batched.reset(seed=seed)[0], sync.reset(seed=seed)[0])
        for actions in random_actions(batched.action_space, 400, seed=8):
            obs_b, _, term_b, trunc_b, _ = batched.step(actions)
            np.testing.assert_array_equal(obs_b, sync.step(actions)[0])
            episodes += int(np.sum(term_b | trunc_b))
    assert episodes >= 2 * StartDraws.BLOCK * NUM_ENVS


def test_each_sub_env_matches_a_single_env_seeded_seed_plus_i():
    batched = gymnasium.make_vec("SafeCartPole-v0", num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = batched.reset(seed=40)
    for i in range(3):
        single_obs, _ = gymnasium.make("SafeCartPole-v0").reset(seed=40 + i)
        np.testing.assert_array_equal(obs[i], single_obs)


def test_cost_limits_pass_through_make_vec_and_are_validated():
    env = gymnasium.make_vec("SafeAcrobot-v0", num_envs=2, vectorization_mode="vector_entry_point", cost_limits=(5, 6))
    assert env.cost_names == ("swing1", "swing2")
    np.testing.assert_array_equal(env.cost_limits, [5.0, 6.0])
    with pytest.raises(ValueError, match="cost_limits"):
        gymnasium.make_vec("SafeAcrobot-v0", num_envs=2, vectorization_mode="vector_entry_point", cost_limits=(5,))


@pytest.mark.parametrize(
    "env_id, actions",
    [
        ("SafeCartPole-v0", np.array([0, 2, 1])),
        ("SafeCartPole-v0", np.array([0.0, 1.0, 1.0])),
        ("SafeCartPole-v0", np.array([0, 1])),
        ("SafeCartPoleContinuous-v0", np.zeros(3)),
        ("SafeCartPoleContinuous-v0", np.array([[0.0], [np.nan], [0.0]])),
    ],
)
def test_bad_batched_actions_raise_value_error_naming_the_space(env_id, actions):
    env = gymnasium.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action space"):
        env.step(actions)


def test_batched_box_actions_beyond_one_are_clipped():
    env = gymnasium.make_vec("SafeCartPoleContinuous-v0", num_envs=2, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    big, _, _, _, _ = env.step(np.array([[5.0], [-5.0]]))
    env.reset(seed=0)
    unit, _, _, _, _ = env.step(np.array([[1.0], [-1.0]]))
    np.testing.assert_array_equal(big, unit)


def test_step_before_reset_and_bad_construction_are_clear_errors():
    env = gymnasium.make_vec("SafeCartPole-v0", num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0, 1]))
    with pytest.raises(ValueError, match="num_envs"):
        SafeVectorEnv(safe_suite.envs.SafeCartPoleEnv, 0, max_episode_steps=200)
    with pytest.raises(ValueError, match="autoreset_mode"):
        SafeVectorEnv(safe_suite.envs.SafeCartPoleEnv, 2, max_episode_steps=200, autoreset_mode=AutoresetMode.DISABLED)


def test_perf_envs_table_times_the_batched_envs_beside_their_physics_limit():
    from safe_suite import perf

    groups = perf.build_candidates(scale=0.01)
    perf.measure(groups, rounds=1, warm_up=False)
    lines = perf.ratio_lines(groups)
    limits = [line for line in lines if "physics limit" in line]
    assert len(limits) == 2 and all(float(line.split()[-1]) > 0 for line in limits)


def test_perf_runs_a_rounds_setup_before_its_clock_starts():
    """A replayed round's seeded reset is its setup: run before every round (and the warm-up), and
    not counted in the round's rate."""
    from safe_suite import perf

    now = [0.0]
    calls = []

    def setup() -> None:
        calls.append("setup")
        now[0] += 100.0  # an expensive reset

    def run() -> None:
        calls.append("run")
        now[0] += 2.0

    candidate = perf.Candidate("replayed", 10, run, [], setup)
    perf.measure([("group", [candidate])], rounds=3, clock=lambda: now[0])
    assert calls == ["setup", "run"] * 4 and candidate.rates == [5.0, 5.0, 5.0]


def test_perf_takes_a_self_timed_rounds_own_seconds_not_its_clocks():
    """A round run in another process (Safety-Gymnasium's worker) returns its seconds on that process's clock:
    the rate is steps over those seconds, whatever this process's clock read meanwhile."""
    from safe_suite import perf

    now = [0.0]
    seconds = iter([4.0, 2.0, 1.0, 5.0])

    def run() -> float:
        now[0] += 100.0  # the wait for the worker: not this process's work
        return next(seconds)

    candidate = perf.Candidate("worker", 10, run, [], self_timed=True)
    perf.measure([("group", [candidate])], rounds=3, clock=lambda: now[0])  # the first is the warm-up's
    assert candidate.rates == [5.0, 10.0, 2.0]


def test_observation_gather_finds_qpos_and_qvel_in_the_observation():
    from safe_suite.envs.vector import observation_gather

    columns, (qpos_at, qvel_at) = observation_gather((0, 2, 1, 3), nq=2)  # CartPole: x, x_dot, theta, theta_dot
    state = np.array([[10.0, 11.0, 12.0, 13.0]])  # qpos (10, 11), qvel (12, 13)
    obs = state.take(columns, axis=1)
    assert obs.tolist() == [[10.0, 12.0, 11.0, 13.0]]
    assert obs[:, qpos_at].tolist() == [[10.0, 11.0]] and obs[:, qvel_at].tolist() == [[12.0, 13.0]]
    assert isinstance(qpos_at, slice) and isinstance(qvel_at, slice)  # views, not copies
    columns, (qpos_at, qvel_at) = observation_gather((3, 0, 1, 2), nq=2)
    obs = state.take(columns, axis=1)
    assert obs[:, qpos_at].tolist() == [[10.0, 11.0]] and obs[:, qvel_at].tolist() == [[12.0, 13.0]]
    assert observation_gather(None, nq=2) == (None, (None, None))


def test_action_controls_are_what_step_sets():
    env = gymnasium.make_vec("SafeCartPole-v0", num_envs=3, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    controls = env.action_controls(np.array([0, 1, 1]))
    env.step(np.array([0, 1, 1]))
    assert controls.shape == (3, 1) and np.array_equal(controls, env._ctrl)
    assert env.get_state()[0].shape == (3, 2) and env.frame_skip == 1
