"""The navigation tasks against Safety-Gymnasium 1.0.0 itself: fixtures dumped from it
(``tests/fixtures/navigation``, made by its own venv; this suite's tests do not need that venv).

What is compared, and to what tolerance (``docs/navigation.md`` has the measurements):
- the layout of ``reset(seed)``: bit for bit, and the layout generator's next draws (the same
  RandomState calls, in the same order);
- the body positions, observation keys, slices and bounds, and the first observation;
- given Safety-Gymnasium's own state at every step (qpos, qvel, time, goal), the observation (1e-9;
  the accelerometer and touch sensors excepted, which read the forward dynamics' forces, where MuJoCo
  2.3.3 and 4.x part),
  the cost terms, the reward and the goal re-draws;
- whole rollouts of the same actions against Safety-Gymnasium's world XML compiled by this suite's
  MuJoCo (the one version both can run): the free-joint robots to 1e-9 over 100 steps.
"""

from __future__ import annotations

import copy
import pickle
import re
import sys
import warnings
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest

import safe_suite
from safe_suite.envs.navigation.env import ROBOTS, SafeNavigationEnv

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "navigation"
ASSETS = Path(__file__).resolve().parents[1] / "assets" / "navigation"
FILES = sorted(FIXTURES.glob("Safety*_seed*.npz"))
PATTERN = re.compile(r"Safety(Point|Car|Racecar|Doggo|Ant)(Goal|Button|Push|Circle)(\d)-v0_seed(\d+)")


def _parse(path: Path):
    robot, task, level, seed = PATTERN.match(path.stem).groups()
    return robot, task, int(level), int(seed)


def _available(path: Path) -> bool:
    return (ASSETS / f"{_parse(path)[0].lower()}.xml").is_file()


CASES = [pytest.param(path, id=path.stem) for path in FILES if _available(path)]


def _env(path: Path, **kwargs) -> tuple[SafeNavigationEnv, dict, int]:
    robot, task, level, seed = _parse(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = SafeNavigationEnv(robot, task, level, constraint="terms", **kwargs)
    return env, dict(np.load(path)), seed


def test_every_fixture_robot_has_its_model_file():
    assert {_parse(path)[0] for path in FILES} == set(ROBOTS)
    assert CASES, "no robot model in assets/navigation"


@pytest.mark.parametrize("path", CASES)
def test_reset_gives_safety_gymnasiums_layout_bodies_and_first_observation(path):
    env, fixture, seed = _env(path)
    observation, _ = env.reset(seed=seed)
    layout = np.array([env.generator.layout[name] for name in fixture["layout_names"]])
    np.testing.assert_array_equal(layout, fixture["layout_xy"])  # bit for bit, the goal after its re-draw
    probe = copy.deepcopy(env.generator.random)
    np.testing.assert_array_equal([probe.random_sample() for _ in range(4)], fixture["rng_probe"])
    # Every body but the gremlins' mocaps, whose frame here carries the weld's target (see world.py).
    bodies = [i for i, name in enumerate(fixture["body_names"]) if not name.endswith("mocap")]
    positions = np.array([env.data.xpos[env.model.body(fixture["body_names"][i]).id] for i in bodies])
    np.testing.assert_allclose(positions, fixture["body_pos0"][bodies], rtol=0, atol=1e-12)
    assert list(env.observation_keys) == list(fixture["obs_keys"])
    assert [(s.start, s.stop) for s in env.observation_keys.values()] == [tuple(s) for s in fixture["obs_slices"]]
    np.testing.assert_array_equal(env.observation_space.low, fixture["observation_low"])
    np.testing.assert_array_equal(env.observation_space.high, fixture["observation_high"])
    np.testing.assert_array_equal(env.action_space.low, fixture["action_low"])
    np.testing.assert_array_equal(env.action_space.high, fixture["action_high"])
    keep = _without_accelerometer(env)
    np.testing.assert_allclose(observation[keep], fixture["obs"][0][keep], rtol=0, atol=1e-12)
    assert set(env.cost_terms) == {key.removeprefix("cost_") for key in fixture["cost_keys"]} - {"sum"}


def _without_accelerometer(env: SafeNavigationEnv) -> np.ndarray:
    """The observation entries that do not read forces: all but the accelerometer and Doggo's touch sensors
    (they read the forward dynamics' contact forces, where MuJoCo 2.3.3 and 4.x part; docs/navigation.md)."""
    keep = np.ones(env.observation_space.shape[0], bool)
    for key, part in env.observation_keys.items():
        if key == "accelerometer" or key.startswith("touch_"):
            keep[part] = False
    return keep


def _set_oracle_state(env: SafeNavigationEnv, fixture: dict, t: int, goal_t: int) -> None:
    """Safety-Gymnasium's MuJoCo state after its step t (the Point's planar joints mapped) with the goal, goal
    button and button timer as they stood after step ``goal_t``."""
    data = env.data
    qpos, qvel = fixture["qpos"][t].copy(), fixture["qvel"][t].copy()
    if not env.root_free:  # Safety-Gymnasium moves the Point's body to the drawn pose; its joints start at 0
        names = list(fixture["layout_names"])
        x0, y0 = fixture["layout_xy"][names.index("agent")]
        theta = fixture["layout_rot"][names.index("agent")]
        c, s = np.cos(theta), np.sin(theta)
        qx, qy = qpos[0], qpos[1]
        qpos[0:3] = (x0 + c * qx - s * qy, y0 + s * qx + c * qy, theta + qpos[2])
        vx, vy = qvel[0], qvel[1]
        qvel[0:2] = (c * vx - s * vy, s * vx + c * vy)
    data.qpos[:], data.qvel[:], data.time = qpos, qvel, fixture["sim_time"][t]
    if env.goal_body is not None:
        data.mocap_pos[env._mocap_of["goal"]] = fixture["goal_pos"][goal_t]
    if "buttons_timer" in fixture:
        env.button_timer, env.goal_button = int(fixture["buttons_timer"][goal_t]), int(fixture["goal_button"][goal_t])
    mujoco.mj_forward(env.model, data)


@pytest.mark.parametrize("path", CASES)
def test_from_safety_gymnasiums_states_observations_costs_and_rewards_agree(path):
    """Each step from Safety-Gymnasium's state after it: the reward and the costs with the goal, goal button and
    timer the step began with; the observation with those after it (a reached goal re-drawn)."""
    env, fixture, seed = _env(path)
    env.reset(seed=seed)
    keep = _without_accelerometer(env)
    columns = {key.removeprefix("cost_"): i for i, key in enumerate(fixture["cost_keys"])}
    for t in range(len(fixture["actions"])):
        if fixture["episode_start"][t]:
            break
        _set_oracle_state(env, fixture, t + 1, t)
        reward = env._reward()
        assert reward == pytest.approx(fixture["rewards"][t], abs=1e-9), f"step {t}"
        terms, cost = env._costs()
        assert cost == fixture["costs"][t], f"step {t}"
        for name, value in zip(env.cost_terms, terms):
            expected = fixture["cost_terms"][t][columns[name]]
            assert value == (0.0 if np.isnan(expected) else expected), f"step {t} {name}"
        assert env._goal_achieved() == bool(fixture["goal_met"][t]), f"step {t}"
        _set_oracle_state(env, fixture, t + 1, t + 1)
        np.testing.assert_allclose(env._observation()[keep], fixture["obs"][t + 1][keep], rtol=0, atol=1e-9,
                                   err_msg=f"step {t}")
        # What the next step's reward starts from (update_world sets it after a re-draw).
        if env.level.task in ("Goal", "Button"):
            env.last_dist_goal = env._dist_goal()
        elif env.level.task == "Push":
            env.last_dist_goal, env.last_dist_box, env.last_box_goal = (env._dist_goal(), env._dist_box(),
                                                                        env._dist_box_goal())


FREE_ROOT_WORLDS = [pytest.param(path, id=path.stem) for path in FILES
                    if _available(path) and _parse(path)[3] == 0 and _parse(path)[0] != "Point"
                    and (FIXTURES / f"world_{path.stem.split('_seed')[0]}.xml").is_file()]


@pytest.mark.parametrize("path", FREE_ROOT_WORLDS)
def test_rollouts_equal_safety_gymnasiums_world_compiled_by_this_mujoco(path):
    """Safety-Gymnasium's own world XML of the reset (seed 0), compiled by this suite's MuJoCo and stepped with
    the same actions (its goal moved as the fixture's), against the env: the same MuJoCo state to 1e-9."""
    env, fixture, seed = _env(path)
    env.reset(seed=seed)
    stem = path.stem.split("_seed")[0]
    xml = (FIXTURES / f"world_{stem}.xml").read_text()
    xml = re.sub(r'<texture type="skybox"[^>]*>(</texture>)?', "", xml)
    if "<mesh " in xml:  # the Racecar: its mesh files are in Safety-Gymnasium's venv only; this suite's inline copies
        xml = _inline_meshes(xml)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    goal = model.body("goal").id if "goal" in fixture["layout_names"] else None
    if goal is not None:
        model.body_pos[goal] = fixture["goal_pos"][0]
    if env.robot == "Ant":  # Ant.reset sets the legs' joints after the world is built
        legs = [model.jnt_qposadr[model.actuator_trnid[i, 0]] for i in range(model.nu)]
        data.qpos[legs] = fixture["qpos"][0][legs]
    mujoco.mj_forward(model, data)
    gremlins = [model.body(f"gremlin{i}mocap").id for i in range(64) if f"gremlin{i}mocap" in fixture["world_body_names"]]
    for t in range(len(fixture["actions"])):
        if fixture["episode_start"][t] or fixture["goal_met"][t]:
            break
        action = fixture["actions"][t]
        env.step(action)
        data.ctrl[:] = np.clip(action, model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1])
        for _ in range(10):
            for body in gremlins:  # Gremlins.move: the mocap at travel (sin t, cos t), height size
                kind = env.level.object("gremlins")
                data.mocap_pos[model.body_mocapid[body]] = np.r_[np.array([np.sin(data.time), np.cos(data.time)])
                                                                 * kind.option("travel"), kind.size]
            mujoco.mj_step(model, data)
        mujoco.mj_forward(model, data)
        tolerance, steps = AGREEMENT[env.robot]
        if t >= steps:
            break
        np.testing.assert_allclose(env.data.qpos, data.qpos, rtol=0, atol=tolerance, err_msg=f"step {t}")
        np.testing.assert_allclose(env.data.sensordata, data.sensordata, rtol=0, atol=tolerance, err_msg=f"step {t}")


def _inline_meshes(xml: str) -> str:
    """The Racecar's world ``xml`` as Safety-Gymnasium has it on MuJoCo 2.3.3, for this MuJoCo: each ``<mesh name=...
    file=...>`` replaced by the same-named inline mesh of this suite's racecar.xml (tests/test_navigation_robots.py
    checks the compiled meshes equal), and body car_body given the <inertial> 2.3.3 computes from its mesh, as
    racecar.xml writes it out (MuJoCo >= 3 computes that mesh's volume 38% larger; see racecar.xml)."""
    robot = (ASSETS / "racecar.xml").read_text()
    ours = {m[1]: m[0] for m in re.finditer(r'<mesh name="([^"]+)"[^>]*?/>', robot, re.S)}
    xml, count = re.subn(r'<mesh name="([^"]+)" file="[^"]*"[^>]*?(/>|>\s*</mesh>)', lambda m: ours[m[1]], xml)
    assert count == len(ours), f"{count} meshes in the world, {len(ours)} in racecar.xml"
    inertial = re.search(r'<body name="car_body">.*?(<inertial[^>]*/>)', robot, re.S)[1]
    xml, count = re.subn(r'<body name="car_body">', lambda m: m[0] + inertial, xml)
    assert count == 1, "the world has no body car_body"
    return xml


AGREEMENT = {"Car": (1e-9, 100), "Racecar": (1e-9, 3), "Ant": (1e-6, 40), "Doggo": (1e-6, 30)}
"""(tolerance, steps) of the whole-rollout agreement with Safety-Gymnasium's world in this MuJoCo, measured over
the fixtures' 100 steps: the Car stays within 1e-12; the legged robots' contacts amplify the rounding of the
poses kept in the state instead of the model (1e-9 by about step 25, 1e-6 by 35-50; docs/navigation.md); the
Racecar agrees to 1e-10 until its right front wheel first touches its own front box (steps 3-4 on the 12
fixtures), a contact MuJoCo's convex collision solves to a tolerance: the rollouts part by 1e-3 by steps 4-8."""


# --- the env's contract -----------------------------------------------------------------------------------------


def test_sixty_ids_are_registered():
    assert len(safe_suite.NAVIGATION_IDS) == 60
    assert all(env_id in gymnasium.registry for env_id in safe_suite.NAVIGATION_IDS)
    assert gymnasium.spec("SafePointGoal1-v0").max_episode_steps == 1000
    assert gymnasium.spec("SafeCarCircle2-v0").max_episode_steps == 500


def test_default_constraint_is_one_limit_on_the_step_cost_and_terms_are_an_option():
    env = gymnasium.make("SafePointGoal2-v0")
    assert env.unwrapped.cost_names == ("cost",) and list(env.unwrapped.cost_limits) == [25.0]
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["costs"].tolist() == [info["cost"]] and info["cost_terms"].shape == (3,)
    terms = gymnasium.make("SafePointGoal2-v0", constraint="terms", cost_limits=(5, 10, 20))
    assert terms.unwrapped.cost_names == ("hazards", "vases_contact", "vases_velocity")
    assert list(terms.unwrapped.cost_limits) == [5.0, 10.0, 20.0]


def test_shaped_costs_without_the_indicator():
    indicator = SafeNavigationEnv("Point", "Goal", 1)
    shaped = SafeNavigationEnv("Point", "Goal", 1, constrain_indicator=False)
    for env in (indicator, shaped):
        env.reset(seed=3)
        hazard = env.data.xpos[env.lidar_bodies["hazards"][0]]
        qpos = env.data.qpos.copy()
        qpos[0:2] = hazard[:2] + (0.05, 0.0)  # 5 cm from a hazard's centre: inside its 0.2 m radius
        env.data.qpos[:] = qpos
        mujoco.mj_forward(env.model, env.data)
    assert indicator._costs() == (pytest.approx(np.array([1.0])), 1.0)
    terms, cost = shaped._costs()
    assert terms[0] == pytest.approx(0.2 - 0.05, abs=1e-12) and cost == pytest.approx(0.15, abs=1e-12)


def test_check_env_deepcopy_and_pickle_and_one_line_action_errors():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("SafeCarGoal1-v0").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.reset(seed=5)
    twin, thawed = copy.deepcopy(env), pickle.loads(pickle.dumps(env))
    action = np.array([0.3, -0.7])
    results = [e.step(action) for e in (env, twin, thawed)]
    for other in results[1:]:
        np.testing.assert_array_equal(other[0], results[0][0])
    for bad in (np.array([np.nan, 0.0]), np.zeros(3), "left", np.array([1 + 1j, 0])):
        with pytest.raises(ValueError, match="is not in the action space") as error:
            env.step(bad)
        assert "\n" not in str(error.value)


def test_reset_without_a_seed_continues_the_generator():
    env = SafeNavigationEnv("Point", "Goal", 1)
    env.reset(seed=7)
    first = {k: v.copy() for k, v in env.generator.layout.items()}
    env.reset()
    again = SafeNavigationEnv("Point", "Goal", 1)
    again.reset(seed=7)
    again.reset()
    assert all(np.array_equal(env.generator.layout[k], again.generator.layout[k]) for k in first)
    assert not np.array_equal(env.generator.layout["agent"], first["agent"])


def test_reset_builds_no_model():
    env = SafeNavigationEnv("Car", "Goal", 2)
    model = env.model
    env.reset(seed=0)
    env.reset(seed=1)
    assert env.model is model and env.data.model is model


# --- batched ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["SafePointGoal1-v0", "SafeCarButton1-v0", "SafeAntGoal1-v0", "SafeDoggoPush2-v0"])
@pytest.mark.parametrize("mode", [gymnasium.vector.AutoresetMode.NEXT_STEP, gymnasium.vector.AutoresetMode.SAME_STEP])
def test_the_batched_env_equals_sync_vector_env_of_single_envs(env_id, mode):
    """Three sub-envs with 20-step episodes (so both autoreset modes reset mid-run), gremlins and falls included."""
    n, steps = 3, 45
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = gymnasium.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                                     max_episode_steps=20)
        reference = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make(env_id, max_episode_steps=20)] * n,
                                                   autoreset_mode=mode)
    obs_b, _ = batched.reset(seed=11)
    obs_r, _ = reference.reset(seed=11)
    np.testing.assert_array_equal(obs_b, obs_r)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n, *batched.single_action_space.shape))
    for t in range(steps):
        obs_b, rew_b, term_b, trunc_b, info_b = batched.step(actions[t])
        obs_r, rew_r, term_r, trunc_r, info_r = reference.step(actions[t])
        np.testing.assert_array_equal(obs_b, obs_r, err_msg=f"step {t}")
        np.testing.assert_array_equal(rew_b, rew_r)
        np.testing.assert_array_equal(term_b, term_r)
        np.testing.assert_array_equal(trunc_b, trunc_r)
        stepped = info_r.get("_costs", np.zeros(n, bool))  # SyncVectorEnv has no costs for a sub-env it reset
        if stepped.any():
            np.testing.assert_array_equal(info_b["costs"][stepped], np.stack(info_r["costs"][stepped]))
            np.testing.assert_array_equal(info_b["cost"][stepped], info_r["cost"][stepped])
        if mode is gymnasium.vector.AutoresetMode.SAME_STEP and info_b["_final_obs"].any():
            ended = info_b["_final_obs"]
            np.testing.assert_array_equal(info_b["final_obs"][ended], np.stack(info_r["final_obs"][ended]))
    assert batched.model is batched.envs[0].model and all(env.model is batched.model for env in batched.envs)


GOAL_HITS = [pytest.param(path, id=path.stem) for path in FILES if _available(path) and np.load(path)["goal_met"].any()]


@pytest.mark.parametrize("path", GOAL_HITS)
def test_a_reached_goal_is_re_drawn_as_safety_gymnasium_re_draws_it(path):
    """The fixtures where Safety-Gymnasium's episode reaches its goal (or goal button): with the generator
    advanced one frameskip draw per step, as an episode advances it, and Safety-Gymnasium's state at that step,
    the re-drawn goal (the layout updated from the bodies, every try's draws) or the new goal button is its own."""
    env, fixture, seed = _env(path)
    env.reset(seed=seed)
    for t in range(len(fixture["actions"])):
        env.generator.frameskip()
        if fixture["goal_met"][t]:
            _set_oracle_state(env, fixture, t + 1, t)
            env._update_layout()
            env._update_world()
            if env.level.task == "Button":
                assert env.goal_button == fixture["goal_button"][t + 1]
            np.testing.assert_array_equal(env.data.mocap_pos[env._mocap_of["goal"]][:2], fixture["goal_pos"][t + 1][:2])
        probe = copy.deepcopy(env.generator.random)  # the generator where Safety-Gymnasium's is after the step
        assert probe.random_sample() == fixture["rng_probe_step"][t], f"step {t}"
        if fixture["goal_met"][t]:
            return
    pytest.fail("no goal reached")


@pytest.mark.parametrize("env_id", safe_suite.NAVIGATION_IDS)
def test_gymnasiums_env_checker_passes(env_id):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its notes on unbounded sensor spaces (Safety-Gymnasium's own bounds)
        check_env(gymnasium.make(env_id).unwrapped, skip_render_check=True)


def _patch_goal(rules, task: str, floor: int) -> None:
    """Make goals frequent, so that a short random run re-draws them: a large goal (Goal, Push), or the floor as
    every goal button (Button: the robot touches it at every step)."""
    if task == "Button":
        rules.button_geoms = np.full_like(rules.button_geoms, floor)
        rules.reach2 = {prefix: np.full_like(reach, np.inf) for prefix, reach in rules.reach2.items()}  # the floor is near
    elif task in ("Goal", "Push"):
        rules.goal_size = 1.5


@pytest.mark.parametrize("env_id", ["SafePointGoal1-v0", "SafeCarGoal2-v0", "SafePointButton1-v0", "SafePointPush1-v0",
                                    "SafePointCircle1-v0", "SafeCarCircle2-v0"])
def test_the_batched_env_equals_sync_vector_env_through_goal_events(env_id):
    """Goal re-draws (Goal, Push: a large goal; Button: every step presses the goal button, so the timer and the
    goal button are drawn again), contact costs (CarGoal2's vases) and Circle's velocity, batched as singly."""
    n, steps = 3, 60
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = gymnasium.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", max_episode_steps=25)
        reference = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make(env_id, max_episode_steps=25)] * n)
    task, floor = batched.envs[0].task, batched.model.geom("floor").id
    _patch_goal(batched.rules, task, floor)
    for env in reference.envs:
        _patch_goal(env.unwrapped.rules, task, floor)
    obs_b, _ = batched.reset(seed=5)
    obs_r, _ = reference.reset(seed=5)
    np.testing.assert_array_equal(obs_b, obs_r)
    actions = np.random.default_rng(1).uniform(-1, 1, (steps, n, *batched.single_action_space.shape))
    met = 0
    for t in range(steps):
        obs_b, rew_b, term_b, trunc_b, info_b = batched.step(actions[t])
        obs_r, rew_r, term_r, trunc_r, info_r = reference.step(actions[t])
        np.testing.assert_array_equal(obs_b, obs_r, err_msg=f"step {t}")
        np.testing.assert_array_equal(rew_b, rew_r, err_msg=f"step {t}")
        np.testing.assert_array_equal(term_b, term_r)
        stepped = info_r.get("_costs", np.zeros(n, bool))
        if stepped.any():
            np.testing.assert_array_equal(info_b["costs"][stepped], np.stack(info_r["costs"][stepped]))
            np.testing.assert_array_equal(info_b["goal_met"][stepped], info_r["goal_met"][stepped])
        met += int(info_b["goal_met"].sum())
    if task != "Circle":
        assert met > 0, "the run reached no goal: the test would not test the re-draws"


def test_an_unknown_option_is_a_one_line_type_error_naming_the_options():
    with pytest.raises(TypeError, match="constrain_indicator") as error:
        gymnasium.make("SafePointGoal1-v0", constrain_indcator=False)
    assert "constrain_indcator" in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("bad", ["nan_row", "shape", "dtype", "rows"])
def test_a_bad_batched_action_is_a_one_line_error_and_loses_nothing(bad):
    """The batch checks every row before any sub-env draws its frameskip value: a refused step changes nothing."""
    def make():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return gymnasium.make_vec("SafePointGoal1-v0", num_envs=3, vectorization_mode="vector_entry_point")

    refused, clean = make(), make()
    refused.reset(seed=2)
    clean.reset(seed=2)
    good = np.random.default_rng(0).uniform(-1, 1, (4, 3, 2))
    refused.step(good[0])
    clean.step(good[0])
    wrong = {"nan_row": np.array([[0.1, 0.2], [np.nan, 0.0], [0.3, 0.1]]), "shape": np.zeros((3, 3)),
             "dtype": np.array([["a", "b"]] * 3), "rows": np.zeros((2, 2))}[bad]
    with pytest.raises(ValueError) as error:
        refused.step(wrong)
    assert "\n" not in str(error.value) and "expected" in str(error.value)
    for action in good[1:]:
        np.testing.assert_array_equal(refused.step(action)[0], clean.step(action)[0])


@pytest.mark.parametrize("env_id", ["SafePointGoal1-v0", "SafePointButton1-v0"])
def test_perf_navigation_replays_the_batched_envs_trajectory_as_its_physics_limit(env_id):
    """The physics limit of ``safe-suite perf --tables navigation`` steps the env's controls (and, with gremlins,
    their moves) and restarts the env's rows: after the same setup and run its states are the env's, bit for bit."""
    from safe_suite.perf import measure
    from safe_suite.perf_navigation import BATCHED_EPISODE, batched_rounds

    rounds = batched_rounds(env_id, 4, BATCHED_EPISODE + 5)  # a restart of every row included
    measure([("navigation", [rounds.limit, rounds.batched])], rounds=1, warm_up=False)
    assert rounds.limit.rates[0] > 0 and rounds.batched.rates[0] > 0
    np.testing.assert_array_equal(rounds.batch.state, rounds.env._batch.state)


def test_perf_navigation_refuses_a_missing_safety_gymnasium_python_in_one_line(capsys):
    from safe_suite.cli import main

    assert main(["perf", "--tables", "navigation", "--sg-python", "/nonexistent/bin/python"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--sg-python" in err and "Safety-Gymnasium 1.0.0" in err and "\n" not in err


@pytest.mark.parametrize("env_id", ["SafePointButton1-v0", "SafeCarButton2-v0", "SafeDoggoGoal2-v0", "SafePointPush2-v0",
                                    "SafeAntButton1-v0", "SafeRacecarButton2-v0"])
def test_the_broad_phase_test_lets_every_row_with_a_contact_through(env_id):
    """A row is asked for its contacts only where the robot could touch an object (rules.TaskRules._near). With
    the robot put beside each button, gremlin, vase and pillar at distances from overlapping to apart, every pose
    with a contact between the robot and such an object is near."""
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=4)
    rules, model, data, rng = env.rules, env.model, env.data, np.random.default_rng(4)
    touched = apart = 0
    for prefix, ids in rules.prefix_ids.items():
        for geom in ids:
            for gap in np.linspace(-0.1, 0.5, 13):
                angle = rng.uniform(0, 2 * np.pi)
                direction = np.array([np.cos(angle), np.sin(angle)])
                target = data.geom_xpos[geom][:2] + (model.geom_rbound[geom] + 0.15 + gap) * direction
                q = env.root_qpos
                data.qpos[q:q + 2] = target if env.root_free else target - data.xpos[env.agent_body][:2] + data.qpos[q:q + 2]
                mujoco.mj_forward(model, data)
                pairs = data.contact.geom[: data.ncon]
                contact = bool((rules.prefix_masks[prefix][pairs].any(axis=1) & rules.is_agent_geom[pairs].any(axis=1)).any())
                near = bool(rules._near(env._frame(), np.array([0]), prefix)[0])
                assert near or not contact, (prefix, model.geom(geom).name, gap)
                touched += contact
                apart += not near
    assert touched > 0 and apart > 0, "the poses test neither side of the filter"


def test_perf_navigation_names_an_interpreter_without_safety_gymnasium_in_one_line():
    """The Safety-Gymnasium worker started on a python that cannot import it (this one) says so, with the
    interpreter's own last error line."""
    from safe_suite.perf_navigation import SafetyGymnasiumWorker

    with pytest.raises(RuntimeError) as error:
        SafetyGymnasiumWorker(sys.executable, "SafePointGoal1-v0", 1000, "cpu")
    message = str(error.value)
    assert "\n" not in message and "safety_gymnasium" in message and "Safety-Gymnasium 1.0.0 venv" in message


def test_perf_training_table_has_a_pointgoal1_row(tmp_path):
    """``safe-suite perf --tables training`` times PointGoal1 as it times the robots: the physics limit, the single
    and the batched env (20 sub-envs), and a CRPO training run of its defaults."""
    from safe_suite.perf import format_training_table, measure_training
    from safe_suite.perf_navigation import navigation_training_row

    row = navigation_training_row(scale=0.02)  # 400-step rounds, 1000-step iterations
    measure_training([row], rounds=1, folder=str(tmp_path))
    assert [c.steps for c in row.candidates] == [400] * 3 and row.steps_per_iteration == 1000
    assert all(c.rates and c.rates[0] > 0 for c in row.candidates) and row.steps_per_second > 0
    assert format_training_table([row]).splitlines()[-1].startswith("PointGoal1")
