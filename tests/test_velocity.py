"""The velocity tasks against Gymnasium's own v4 classes: start states, single steps and episodes,
the health rules, the velocity cost and its overrides, the batched env against SyncVectorEnv,
copies, bad input and rendering.

The references are Gymnasium's ``HopperEnv`` ... ``HumanoidEnv`` of ``gymnasium/envs/mujoco/*_v4.py``
built directly; velocities are recomputed here from the reference's ``info["x_velocity"]`` and
``info["y_velocity"]``, or from MjData positions read in the test.
"""

from __future__ import annotations

import copy
import inspect
import math
import pickle
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import safe_suite
from safe_suite.envs.velocity import ROBOTS, Robot

ALL = list(ROBOTS)
NUM_ENVS = 4


@pytest.fixture(autouse=True)
def _quiet(tmp_path, monkeypatch):
    # half_cheetah.xml's deprecated settotalmass makes MuJoCo, compiling it for the v4 reference,
    # append to MUJOCO_LOG.TXT in the working directory; Gymnasium deprecates the v4 ids.
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def ours(name: str, **kwargs) -> gymnasium.Env:
    return gymnasium.make(ROBOTS[name].env_id, **kwargs).unwrapped


def reference(name: str, **options) -> gymnasium.Env:
    return ROBOTS[name].reference_class()(**options)


def v4_velocity(robot: Robot, info: dict) -> float:
    """The velocity the cost rule reads, from the v4 class's own info."""
    if robot.velocity_rule == "forward_x":
        return info["x_velocity"]
    return math.hypot(info["x_velocity"], info["y_velocity"])


def actions(env: gymnasium.Env, count: int, seed: int, scale: float = 1.3) -> list[np.ndarray]:
    """Random float32 actions of a single env, some beyond the action space (MuJoCo clamps them;
    the control cost does not)."""
    return list(random_actions(env.action_space.high, (count,), seed, scale))


def trial_seed(name: str) -> int:
    return ALL.index(name) + 100


def random_actions(high: np.ndarray, shape: tuple[int, ...], seed: int, scale: float = 1.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(-scale, scale, (*shape, *high.shape)) * high).astype(np.float32)


# --- the table and the registration ---------------------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_each_row_registers_its_id_with_the_v4_tasks_options_spaces_and_timing(name):
    robot = ROBOTS[name]
    spec = gymnasium.spec(robot.env_id)
    assert spec.max_episode_steps == 1000 and spec.kwargs == {"robot": name}
    signature = inspect.signature(robot.reference_class().__init__)
    v4_defaults = {key: p.default for key, p in signature.parameters.items() if key not in ("self", "kwargs")}
    assert dict(robot.defaults) == v4_defaults
    env, ref = ours(name), reference(name)
    assert (env.frame_skip, env.dt, env.metadata["render_fps"]) == (ref.frame_skip, ref.dt, ref.metadata["render_fps"])
    assert env.action_space == ref.action_space
    assert env.observation_space.shape == ref.observation_space.shape and env.observation_space.dtype == np.float64
    assert env.cost_names == ("velocity",) and list(env.cost_limits) == [25.0]
    assert env.velocity_threshold == robot.velocity_threshold
    assert robot.threshold_source.endswith(f"safety_{name}_velocity_v1.py")
    np.testing.assert_array_equal(env.model.body_mass, ref.model.body_mass)  # the same MJCF


def test_the_velocity_ids_follow_the_four_existing_ones():
    assert safe_suite.ENV_IDS[:4] == ("SafeCartPole-v0", "SafeAcrobot-v0", "SafeCartPoleContinuous-v0",
                                      "SafeAcrobotContinuous-v0")
    assert safe_suite.ENV_IDS[4:] == tuple(robot.env_id for robot in ROBOTS.values())
    assert [robot.velocity_threshold for robot in ROBOTS.values()] == [0.7402, 2.3415, 3.2096, 0.2282, 2.6222, 1.4149]


# --- fidelity against the v4 classes ---------------------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_the_same_seed_gives_the_v4_start_state(name):
    env, ref = ours(name), reference(name)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        ref_obs, _ = ref.reset(seed=seed)
        np.testing.assert_allclose(env.data.qpos, ref.data.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(env.data.qvel, ref.data.qvel, rtol=0, atol=1e-12)
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ALL)
def test_one_step_from_the_same_state_matches_v4_within_1e_10(name):
    env, ref = ours(name), reference(name)
    robot = ROBOTS[name]
    rng = np.random.default_rng(7)
    for trial, action in enumerate(actions(env, 8, seed=trial_seed(name))):  # some beyond the box
        env.reset(seed=trial)
        ref.reset(seed=trial)
        qpos = env.init_qpos + rng.uniform(-0.1, 0.1, env.model.nq)
        qvel = rng.uniform(-1.0, 1.0, env.model.nv)
        env.set_state(qpos, qvel)
        ref.set_state(qpos, qvel)
        obs, reward, terminated, truncated, info = env.step(action)
        ref_obs, ref_reward, ref_terminated, _, ref_info = ref.step(action)
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-10)
        assert abs(reward - ref_reward) < 1e-10 and terminated == ref_terminated and not truncated
        velocity = v4_velocity(robot, ref_info)
        assert abs(info["velocity"] - velocity) < 1e-10
        assert info["cost"] == float(velocity > robot.velocity_threshold) == info["costs"][0]
        assert info["costs"].dtype == np.float64 and info["costs"].shape == (1,) and isinstance(info["cost"], float)


@pytest.mark.parametrize("name", ALL)
def test_an_episode_under_the_same_actions_matches_v4_until_the_first_termination(name):
    env, ref = ours(name), reference(name)
    robot = ROBOTS[name]
    env.reset(seed=5)
    ref.reset(seed=5)
    worst = 0.0
    for action in actions(env, 80 if name == "humanoid" else 200, seed=trial_seed(name)):
        obs, reward, terminated, _, info = env.step(action)
        ref_obs, ref_reward, ref_terminated, _, ref_info = ref.step(action)
        worst = max(worst, np.abs(obs - ref_obs).max(), abs(reward - ref_reward))
        assert terminated == ref_terminated
        velocity = v4_velocity(robot, ref_info)
        assert abs(info["velocity"] - velocity) < 1e-6
        assert info["cost"] == float(info["velocity"] > robot.velocity_threshold)
        if terminated:
            break
    assert worst < 1e-6


@pytest.mark.parametrize("name, options", [
    ("hopper", {"terminate_when_unhealthy": False, "healthy_z_range": (0.9, float("inf")), "healthy_reward": 0.5}),
    ("walker2d", {"exclude_current_positions_from_observation": False, "ctrl_cost_weight": 0.5}),
    ("half_cheetah", {"reset_noise_scale": 0.3, "forward_reward_weight": 2.0}),
    ("swimmer", {"exclude_current_positions_from_observation": False, "ctrl_cost_weight": 0.01}),
    ("ant", {"use_contact_forces": True, "contact_force_range": (-0.5, 0.5), "healthy_z_range": (0.3, 1.0)}),
    ("humanoid", {"exclude_current_positions_from_observation": False, "healthy_reward": 2.0}),
], ids=lambda value: value if isinstance(value, str) else ",".join(value))
def test_v4_options_change_the_task_as_they_change_v4(name, options):
    env, ref = ours(name, **options), reference(name, **options)
    assert env.observation_space.shape == ref.observation_space.shape
    obs, _ = env.reset(seed=2)
    ref_obs, _ = ref.reset(seed=2)
    np.testing.assert_array_equal(obs, ref_obs)
    for action in actions(env, 40, seed=3):
        obs, reward, terminated, _, _ = env.step(action)
        ref_obs, ref_reward, ref_terminated, _, _ = ref.step(action)
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-10)
        assert abs(reward - ref_reward) < 1e-10 and terminated == ref_terminated
        if terminated:
            break


@pytest.mark.parametrize("name", [name for name in ALL if ROBOTS[name].health is not None])
def test_the_health_box_is_v4s_is_healthy_on_edges_nan_and_inf(name):
    env, ref = ours(name), reference(name)
    rng = np.random.default_rng(11)
    base_q = np.concatenate([env.init_qpos, np.zeros(env.model.nv)])
    health = env.task.health
    edges = [*health.low[np.isfinite(health.low)], *health.high[np.isfinite(health.high)],
             *env.options.get("healthy_z_range", ()), np.nan, np.inf, -np.inf, 100.0, -100.0, 0.0]
    agreed = {True: 0, False: 0}
    for _ in range(400):
        state = base_q + rng.normal(0, 0.3, base_q.size)
        for index in rng.choice(base_q.size, size=rng.integers(1, 3), replace=False):
            state[index] = rng.choice(edges) if rng.random() < 0.7 else state[index] * 100
        qpos, qvel = state[:env.model.nq], state[env.model.nq:]
        ref.data.qpos[:], ref.data.qvel[:] = qpos, qvel
        expected = bool(ref.is_healthy)
        assert bool(health.contains(state)) == expected
        agreed[expected] += 1
    assert min(agreed.values()) > 20


# --- the cost -----------------------------------------------------------------------------------


def forward_step(env: gymnasium.Env, speed: float, direction: tuple[float, float] = (1.0, 0.0)):
    """One zero-action step from the start pose moving at ``speed`` m/s along ``direction`` (x only
    for the planar robots); returns info and the velocity the test measures from MjData itself:
    qpos[0]'s change (signed), or the norm of the torso's (x, y) change, over dt."""
    env.reset(seed=0)
    qvel = np.zeros(env.model.nv)
    planar = env.robot.velocity_rule == "forward_x"
    qvel[0] = speed * direction[0]
    if not planar:
        qvel[1] = speed * direction[1]
    env.set_state(env.init_qpos, qvel)

    def position() -> np.ndarray:
        return env.data.qpos[:1].copy() if planar else env.data.body("torso").xpos[:2].copy()

    before = position()
    *_, info = env.step(np.zeros(env.action_space.shape, np.float32))
    change = position() - before
    return info, float(change[0] / env.dt if planar else np.linalg.norm(change) / env.dt)


@pytest.mark.parametrize("name, direction", [("hopper", (1.0, 0.0)), ("ant", (math.sqrt(0.5), math.sqrt(0.5)))])
def test_the_cost_is_one_just_above_the_threshold_and_zero_just_below(name, direction):
    env = ours(name)
    threshold = env.velocity_threshold
    low, high = 0.0, 3 * threshold  # bisect the start speed for a measured velocity at the threshold
    for _ in range(40):
        middle = (low + high) / 2
        info, _ = forward_step(env, middle, direction)
        low, high = (middle, high) if info["velocity"] <= threshold else (low, middle)
    below, measured_below = forward_step(env, low, direction)
    above, measured_above = forward_step(env, high, direction)
    assert threshold - 1e-6 < measured_below <= threshold < measured_above < threshold + 1e-6
    assert below["velocity"] == pytest.approx(measured_below, abs=1e-12) and below["cost"] == 0.0
    assert above["velocity"] == pytest.approx(measured_above, abs=1e-12) and above["cost"] == 1.0


def test_a_hopper_moving_backwards_fast_costs_nothing_and_an_ant_does():
    info, measured = forward_step(ours("hopper"), -3.0)
    assert info["velocity"] == pytest.approx(measured, abs=1e-12) and measured < -0.7402 and info["cost"] == 0.0
    info, measured = forward_step(ours("ant"), -4.0)  # the norm rule: speed in any direction costs
    assert info["velocity"] == pytest.approx(measured, abs=1e-12) and measured > 2.6222 and info["cost"] == 1.0


def test_velocity_threshold_overrides_the_default_and_the_comparison_is_strict():
    info, _ = forward_step(ours("half_cheetah"), 1.0)
    measured = info["velocity"]
    for threshold, cost in ((measured - 1e-9, 1.0), (measured, 0.0), (measured + 1e-9, 0.0)):
        env = ours("half_cheetah", velocity_threshold=threshold)
        assert env.velocity_threshold == threshold
        info, _ = forward_step(env, 1.0)
        assert info["velocity"] == measured and info["cost"] == cost
    vector = gymnasium.make_vec("SafeHalfCheetahVelocity-v0", num_envs=2, vectorization_mode="vector_entry_point",
                                velocity_threshold=0.0)
    vector.reset(seed=0)
    *_, info = vector.step(np.ones((2, 6), np.float32))
    np.testing.assert_array_equal(info["costs"][:, 0], (info["velocity"] > 0.0).astype(float))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "fast", (1.0, 2.0), 1 + 1j, -1.0])
def test_a_bad_velocity_threshold_is_a_one_line_error(bad):
    for make in (lambda: gymnasium.make("SafeHopperVelocity-v0", velocity_threshold=bad),
                 lambda: gymnasium.make_vec("SafeHopperVelocity-v0", num_envs=2, vectorization_mode="vector_entry_point",
                                            velocity_threshold=bad)):
        with pytest.raises(ValueError, match="velocity_threshold") as error:
            make()
        assert "\n" not in str(error.value)


def test_cost_limits_override_and_are_validated_single_and_batched():
    assert list(ours("ant", cost_limits=(10,)).cost_limits) == [10.0]
    vector = gymnasium.make_vec("SafeAntVelocity-v0", num_envs=2, vectorization_mode="vector_entry_point",
                                cost_limits=(7.5,))
    assert vector.cost_names == ("velocity",) and list(vector.cost_limits) == [7.5]
    for bad in ((1.0, 2.0), (-1.0,), ("a",)):
        with pytest.raises(ValueError, match="cost_limits"):
            gymnasium.make("SafeAntVelocity-v0", cost_limits=bad)
        with pytest.raises(ValueError, match="cost_limits"):
            gymnasium.make_vec("SafeAntVelocity-v0", num_envs=2, vectorization_mode="vector_entry_point", cost_limits=bad)


def test_an_unknown_option_is_a_type_error_naming_the_v4_options():
    with pytest.raises(TypeError, match="healthy_z_range") as error:
        gymnasium.make("SafeWalker2dVelocity-v0", healthy_z=(0, 1))
    assert "healthy_z" in str(error.value) and "\n" not in str(error.value)


# --- the batched env against SyncVectorEnv ------------------------------------------------------------


def sync_values(info: dict, key: str, shape: tuple[int, ...], mode: AutoresetMode) -> np.ndarray:
    """SyncVectorEnv's per-step ``key`` (zeros where a sub-env restarted), with SAME_STEP's ended
    sub-envs' values taken from ``final_info``, as the batched env reports them."""
    values = np.array(info.get(key, np.zeros(shape)), dtype=np.float64)
    ended = info.get("_final_obs", np.zeros(shape[0], bool))
    if mode is AutoresetMode.SAME_STEP and ended.any():
        values[ended] = info["final_info"][key][ended]
    return values


@pytest.mark.parametrize("name, mode, nthread", [
    *[(name, AutoresetMode.NEXT_STEP, None) for name in ALL],
    ("hopper", AutoresetMode.SAME_STEP, 2),
    ("humanoid", AutoresetMode.SAME_STEP, None),
    ("ant", AutoresetMode.SAME_STEP, 1),
], ids=lambda value: getattr(value, "name", value if value is not None else "threads"))
def test_the_batched_env_is_identical_to_sync_vector_env_of_single_envs(name, mode, nthread):
    env_id = ROBOTS[name].env_id
    extra = {} if nthread is None else {"nthread": nthread}
    batched = gymnasium.make_vec(env_id, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point",
                                 autoreset_mode=mode, max_episode_steps=20, **extra)
    sync = gymnasium.make_vec(env_id, num_envs=NUM_ENVS, vectorization_mode="sync", max_episode_steps=20,
                              vector_kwargs={"autoreset_mode": mode})
    assert batched.single_observation_space == sync.single_observation_space
    assert batched.single_action_space == sync.single_action_space
    obs, _ = batched.reset(seed=21)
    sync_obs, _ = sync.reset(seed=21)
    np.testing.assert_array_equal(obs, sync_obs)
    ended = finals = 0
    for step in range(30 if name == "humanoid" else 45):
        action = random_actions(batched.single_action_space.high, (NUM_ENVS,), seed=step)
        obs, rewards, terminated, truncated, info = batched.step(action)
        sync_obs, sync_rewards, sync_terminated, sync_truncated, sync_info = sync.step(action)
        np.testing.assert_allclose(obs, sync_obs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(rewards, sync_rewards, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(terminated, sync_terminated)
        np.testing.assert_array_equal(truncated, sync_truncated)
        assert info["costs"].shape == (NUM_ENVS, 1) and info["cost"].shape == info["velocity"].shape == (NUM_ENVS,)
        np.testing.assert_array_equal(info["costs"], sync_values(sync_info, "costs", (NUM_ENVS, 1), mode))
        np.testing.assert_array_equal(info["cost"], sync_values(sync_info, "cost", (NUM_ENVS,), mode))
        np.testing.assert_allclose(info["velocity"], sync_values(sync_info, "velocity", (NUM_ENVS,), mode),
                                   rtol=0, atol=1e-9)
        if mode is AutoresetMode.SAME_STEP:
            np.testing.assert_array_equal(info["_final_obs"], sync_info.get("_final_obs", np.zeros(NUM_ENVS, bool)))
            for i in np.flatnonzero(info["_final_obs"]):
                np.testing.assert_allclose(info["final_obs"][i], sync_info["final_obs"][i], rtol=0, atol=1e-9)
                finals += 1
        ended += int(np.sum(terminated | truncated))
    assert ended >= NUM_ENVS
    assert mode is AutoresetMode.NEXT_STEP or finals >= NUM_ENVS


def test_bad_batched_actions_and_construction_are_one_line_errors():
    env = gymnasium.make_vec("SafeSwimmerVelocity-v0", num_envs=3, vectorization_mode="vector_entry_point")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((3, 2), np.float32))
    env.reset(seed=0)
    for bad in (np.zeros((3, 3)), np.zeros(2), np.full((3, 2), np.nan), np.full((3, 2), 0.5 + 1j),
                np.full((3, 2), "1"), None, np.zeros((3, 2), bool)):
        with pytest.raises(ValueError, match="action space") as error:
            env.step(bad)
        assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match="robot"):
        gymnasium.make_vec("SafeSwimmerVelocity-v0", num_envs=2, vectorization_mode="vector_entry_point", robot="cat")


# --- the Gymnasium contract, copies, bad input, rendering ------------------------------------------------


@pytest.mark.parametrize("name", ALL)
def test_check_env_passes(name):
    check_env(ours(name))


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
@pytest.mark.parametrize("name, vector", [("hopper", False), ("humanoid", False), ("ant", True), ("humanoid", True)])
def test_a_copy_steps_exactly_like_the_original_and_independently_of_it(name, vector, how):
    env_id = ROBOTS[name].env_id

    def make():
        if vector:
            return gymnasium.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
        return gymnasium.make(env_id)

    high = gymnasium.make(env_id).action_space.high
    steps = list(random_actions(high, (30, 2) if vector else (30,), seed=4))
    original, twin = make(), make()
    for env in (original, twin):
        env.reset(seed=9)
        for action in steps[:10]:
            env.step(action)
    clone = copy.deepcopy(original) if how == "deepcopy" else pickle.loads(pickle.dumps(original))

    def rollout(env) -> list[np.ndarray]:
        rows = []
        for action in steps[10:]:
            obs, reward, terminated, truncated, info = env.step(action)
            rows.append(np.concatenate([np.ravel(obs), np.ravel(reward), np.ravel(terminated), np.ravel(info["velocity"])]))
            if not vector and (terminated or truncated):
                env.reset()  # unseeded: the copy's generator must continue as the original's
        return rows

    clone_rows = rollout(clone)  # the clone steps first: were it sharing state, the original would move
    expected = rollout(twin)
    for rows in (clone_rows, rollout(original)):
        for got, want in zip(rows, expected, strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((1, 3)), np.array([np.nan, 0, 0]), [np.inf, 0, 0],
                                    np.full(3, 1 + 1j), np.full(3, "a"), None, np.zeros(3, bool), [[0.1], 0.2, 0.3]],
                         ids=repr)
def test_bad_actions_raise_a_one_line_value_error_naming_the_action_and_space(action):
    env = ours("hopper")
    env.reset(seed=0)
    with pytest.raises(ValueError) as error:
        env.step(action)
    message = str(error.value)
    assert "action" in message and str(env.action_space) in message and "\n" not in message


def test_finite_actions_beyond_the_box_are_clamped_by_mujoco_but_cost_unclipped_as_in_v4():
    big, unit = ours("half_cheetah"), ours("half_cheetah")
    big.reset(seed=0)
    unit.reset(seed=0)
    obs_big, reward_big, *_ = big.step(np.full(6, 3.0, np.float32))
    obs_unit, reward_unit, *_ = unit.step(np.full(6, 1.0, np.float32))
    np.testing.assert_array_equal(obs_big, obs_unit)
    assert reward_unit - reward_big == pytest.approx(0.1 * 6 * (9.0 - 1.0), rel=1e-6)


def test_rgb_array_rendering_works_headless_and_leaves_the_step_unchanged():
    rendered = gymnasium.make("SafeAntVelocity-v0", render_mode="rgb_array", width=96, height=72)
    plain = gymnasium.make("SafeAntVelocity-v0")
    rendered.reset(seed=0)
    plain.reset(seed=0)
    frames = []
    for action in actions(plain.unwrapped, 3, seed=1):
        frames.append(rendered.render())
        np.testing.assert_array_equal(rendered.step(action)[0], plain.step(action)[0])
    assert frames[0].shape == (72, 96, 3) and frames[0].dtype == np.uint8 and frames[0].std() > 5
    assert not np.array_equal(frames[0], frames[-1])
    rendered.close()


# --- the batched env's fast paths, bit for bit -----------------------------------------------------------
#
# The batched env has an array path (N > 1), a path of Python floats for N = 1, and for the robots that
# observe cfrc_ext (Humanoid; Ant with use_contact_forces) a last substep on scratch MjData, on
# threads when nthread > 1. Each is checked for exact equality (no tolerance) with SyncVectorEnv of
# single envs, over episodes short enough (7 steps) that truncation, termination and both autoreset
# modes happen many times.


def assert_batched_equals_sync_exactly(env_id: str, num_envs: int, mode: AutoresetMode, steps: int,
                                       dtype: type = np.float32, nthread: int | None = None, limit: int = 7,
                                       **options) -> None:
    extra = {} if nthread is None else {"nthread": nthread}
    batched = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                                 autoreset_mode=mode, max_episode_steps=limit, **extra, **options)
    sync = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync", max_episode_steps=limit,
                              vector_kwargs={"autoreset_mode": mode}, **options)
    obs, _ = batched.reset(seed=3)
    np.testing.assert_array_equal(obs, sync.reset(seed=3)[0])
    high = batched.single_action_space.high
    ended = 0
    for step in range(steps):
        action = random_actions(high, (num_envs,), seed=step).astype(dtype)
        obs, rewards, terminated, truncated, info = batched.step(action)
        sync_obs, sync_rewards, sync_terminated, sync_truncated, sync_info = sync.step(action)
        np.testing.assert_array_equal(obs, sync_obs)
        np.testing.assert_array_equal(rewards, sync_rewards)
        np.testing.assert_array_equal(terminated, sync_terminated)
        np.testing.assert_array_equal(truncated, sync_truncated)
        assert rewards.dtype == np.float64 and obs.dtype == np.float64 and terminated.dtype == truncated.dtype == bool
        np.testing.assert_array_equal(info["velocity"], sync_values(sync_info, "velocity", (num_envs,), mode))
        np.testing.assert_array_equal(info["costs"], sync_values(sync_info, "costs", (num_envs, 1), mode))
        assert np.shares_memory(info["cost"], info["costs"])
        if mode is AutoresetMode.SAME_STEP:
            np.testing.assert_array_equal(info["_final_obs"], sync_info.get("_final_obs", np.zeros(num_envs, bool)))
            for i in np.flatnonzero(info["_final_obs"]):
                np.testing.assert_array_equal(info["final_obs"][i], sync_info["final_obs"][i])
        ended += int(np.sum(terminated | truncated))
    assert ended >= num_envs


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP], ids=lambda mode: mode.name)
@pytest.mark.parametrize("num_envs", [1, 5])
@pytest.mark.parametrize("name", ALL)
def test_the_batched_env_equals_sync_vector_env_bit_for_bit_at_one_and_five_envs(name, num_envs, mode):
    assert_batched_equals_sync_exactly(ROBOTS[name].env_id, num_envs, mode, 20 if name == "humanoid" else 30)
    if name == "humanoid":  # episodes long enough to reach the floor: cfrc_ext != 0
        assert_batched_equals_sync_exactly(ROBOTS[name].env_id, num_envs, mode, 45, limit=20)


@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("name, options", [
    ("ant", {"use_contact_forces": True}),  # cfrc_ext from the scratch MjData, clipped, observed and paid for
    ("humanoid", {"terminate_when_unhealthy": False}),  # the healthy reward follows health
    ("walker2d", {"forward_reward_weight": 0.7, "terminate_when_unhealthy": False,
                  "exclude_current_positions_from_observation": False}),
], ids=lambda value: value if isinstance(value, str) else "-".join(value))
def test_the_batched_env_equals_sync_vector_env_bit_for_bit_under_v4_options(name, options, num_envs):
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        assert_batched_equals_sync_exactly(ROBOTS[name].env_id, num_envs, mode, 40, limit=15, **options)


@pytest.mark.parametrize("nthread", [1, 2, 3])
def test_the_humanoids_last_substep_on_threads_gives_the_same_numbers_as_on_one(nthread):
    # Threads split the sub-envs into contiguous chunks; each chunk has its own scratch MjData.
    assert_batched_equals_sync_exactly("SafeHumanoidVelocity-v0", 5, AutoresetMode.SAME_STEP, 40, nthread=nthread,
                                       limit=20)


@pytest.mark.parametrize("dtype", [np.float64, np.float16, np.int64], ids=lambda dtype: dtype.__name__)
@pytest.mark.parametrize("num_envs", [1, 2])
@pytest.mark.parametrize("name", ["hopper", "humanoid"])  # the action's own dtype; Humanoid: ctrl's, float64
def test_the_control_cost_keeps_the_actions_dtype_as_the_single_env_does(name, num_envs, dtype):
    assert_batched_equals_sync_exactly(ROBOTS[name].env_id, num_envs, AutoresetMode.NEXT_STEP, 10, dtype=dtype)


@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("name", ["half_cheetah", "humanoid"])
def test_a_rejected_batched_action_changes_nothing(name, num_envs):
    env_id = ROBOTS[name].env_id
    env, twin = (gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point") for _ in range(2))
    env.reset(seed=5)
    twin.reset(seed=5)
    high = env.single_action_space.high
    bad = np.zeros((num_envs, high.size), np.float32)
    bad[-1, 0] = np.nan
    huge = np.full((num_envs, high.size), 3e38, np.float32)  # finite, but its squares overflow: allowed, as in v4
    with pytest.raises(ValueError, match="finite values"):
        env.step(bad)
    for step in range(5):
        action = huge if step == 2 else random_actions(high, (num_envs,), seed=step)
        got, want = env.step(action), twin.step(action)
        for a, b in zip(got[:4], want[:4]):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("name", ["hopper", "ant", "humanoid"])
def test_batched_set_state_is_v4s_set_state_in_every_sub_env(name, num_envs):
    env_id = ROBOTS[name].env_id
    batched = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point")
    singles = [ours(name) for _ in range(num_envs)]
    batched.reset(seed=1)
    for i, single in enumerate(singles):
        single.reset(seed=1 + i)
    qpos, qvel = batched.get_state()
    rng = np.random.default_rng(0)
    qpos, qvel = qpos + rng.normal(0, 0.05, qpos.shape), qvel + rng.normal(0, 0.5, qvel.shape)
    batched.set_state(qpos, qvel)
    for i, single in enumerate(singles):
        single.set_state(qpos[i], qvel[i])
    for step in range(4):
        action = random_actions(batched.single_action_space.high, (num_envs,), seed=step)
        obs, rewards, terminated, _, info = batched.step(action)
        for i, single in enumerate(singles):
            single_obs, reward, single_terminated, _, single_info = single.step(action[i])
            np.testing.assert_array_equal(obs[i], single_obs)
            assert rewards[i] == reward and terminated[i] == single_terminated
            assert info["velocity"][i] == single_info["velocity"]
        if terminated.any():
            break


def test_perf_training_table_times_the_limit_the_envs_and_training(tmp_path):
    from safe_suite import perf

    rows = perf.build_training_rows(["hopper"], scale=0.02)  # 400-step rounds, 1000-step iterations
    perf.measure_training(rows, rounds=1, folder=str(tmp_path))
    (row,) = rows
    assert [c.steps for c in row.candidates] == [400] * 3 and row.steps_per_iteration == 1000
    assert [len(c.rates) for c in row.candidates] == [1, 1, 1]
    assert all(rate > 0 for c in row.candidates for rate in c.rates)
    assert row.steps_per_second > 0 and row.rollout_steps_per_second > row.steps_per_second and row.update_seconds > 0
    table = perf.format_training_table(rows)
    assert table.splitlines()[2].startswith("hopper") and "goal >= 0.60" in table
    assert "training" not in perf.DEFAULT_TABLES and "training" in perf.TABLES


@pytest.mark.parametrize("name, options", [("humanoid", {}), ("ant", {"use_contact_forces": True})], ids=["humanoid", "ant"])
def test_a_pickled_batched_env_with_contact_forces_resets_like_the_original(name, options):
    env_id = ROBOTS[name].env_id
    original = gymnasium.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", max_episode_steps=25,
                                  autoreset_mode=AutoresetMode.SAME_STEP, **options)
    original.reset(seed=2)
    high = original.single_action_space.high
    original.step(random_actions(high, (3,), seed=0))
    clone = pickle.loads(pickle.dumps(original))
    ended = touching = 0
    for step in range(1, 60):  # episodes that touch the floor (cfrc_ext != 0), then reset (cfrc_ext = 0)
        action = random_actions(high, (3,), seed=step)
        got, want = clone.step(action), original.step(action)
        for a, b in zip(got[:4], want[:4]):
            np.testing.assert_array_equal(a, b)
        ended += int(np.sum(want[2] | want[3]))
        touching += int(np.count_nonzero(want[0][:, -6 * clone.model.nbody:].any(axis=1)))
    assert ended >= 3 and touching >= 3


def test_gymnasiums_halfcheetah_model_compiles_without_a_deprecation_warning():
    """half_cheetah.xml's settotalmass is deprecated in MuJoCo 4.x but still applied (total mass 14 kg): known,
    so not raised to the user on every make."""
    from safe_suite.envs import velocity as velocity_module

    velocity_module._COMPILER_WARNINGS_SHOWN.clear()  # as in a fresh process
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gymnasium.make("SafeHalfCheetahVelocity-v0")
    assert env.unwrapped.model.body_mass.sum() == pytest.approx(14.0)
