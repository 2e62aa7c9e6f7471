"""Faults a user can run into: copies of an env that must keep stepping, bad inputs that must be
refused with a one-line ValueError, and the memory one env's model costs.

The copy and bad-input tests run over ``safe_suite.ENV_IDS``, so every registered task is held to
them, single and batched (``make_vec(..., vectorization_mode="vector_entry_point")``).
"""

from __future__ import annotations

import copy
import pickle

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium import spaces

import safe_suite
from safe_suite.envs.base import load_model

NUM_ENVS = 3
WARMUP_STEPS = 5  # steps before the copy is taken
STEPS = 60  # steps after it: several CartPole episodes, so unseeded resets are exercised too
COPIES = {
    "deepcopy": copy.deepcopy,
    "pickle": lambda env: pickle.loads(pickle.dumps(env)),
}


def make(env_id: str, vector: bool):
    if vector:
        return gymnasium.make_vec(env_id, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point")
    return gymnasium.make(env_id)


def sample_actions(space: gymnasium.Space, count: int, seed: int) -> list:
    space.seed(seed)
    return [space.sample() for _ in range(count)]


def rollout(env, actions: list, vector: bool) -> list[np.ndarray]:
    """Each step's observation, reward, termination, truncation and costs as one row.

    A single env is reset without a seed when its episode ends (its own generator draws the start),
    a vector env resets itself.
    """
    rows = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        rows.append(np.concatenate([np.ravel(x).astype(np.float64) for x in (obs, reward, terminated, truncated, info["costs"])]))
        if not vector and (terminated or truncated):
            rows.append(env.reset()[0])
    return rows


def assert_same_rows(rows: list[np.ndarray], expected: list[np.ndarray]) -> None:
    assert len(rows) == len(expected)
    for step, (row, want) in enumerate(zip(rows, expected, strict=True)):
        np.testing.assert_array_equal(row, want, err_msg=f"step {step}")


def quoted(value) -> str:
    """The start of ``repr(value)`` with its line breaks folded, as an error message quotes it
    (a long repr may be cut short there)."""
    return " ".join(repr(value).split())[:60]


# --- copying an env ---------------------------------------------------------------------------


@pytest.mark.parametrize("how", COPIES)
@pytest.mark.parametrize("vector", [False, True], ids=["single", "vector"])
@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_a_copy_steps_exactly_like_the_original_and_independently_of_it(env_id, vector, how):
    original = make(env_id, vector)
    warmup = sample_actions(original.action_space, WARMUP_STEPS, seed=1)
    actions = sample_actions(original.action_space, STEPS, seed=2)
    original.reset(seed=3)
    rollout(original, warmup, vector)

    clone = COPIES[how](original)
    # The copy steps first and alone: were it still sharing state with the original (MjData, the
    # batch, a generator), the original's steps below would start where the copy left off.
    clone_rows = rollout(clone, actions, vector)
    original_rows = rollout(original, actions, vector)

    reference = make(env_id, vector)
    reference.reset(seed=3)
    rollout(reference, warmup, vector)
    reference_rows = rollout(reference, actions, vector)

    assert_same_rows(clone_rows, reference_rows)
    assert_same_rows(original_rows, reference_rows)
    # The copy's random generators continue as the original's: the next unseeded reset agrees.
    clone_start, original_start, reference_start = (env.reset()[0] for env in (clone, original, reference))
    np.testing.assert_array_equal(clone_start, reference_start)
    np.testing.assert_array_equal(original_start, reference_start)


@pytest.mark.parametrize("how", COPIES)
def test_a_batched_copy_keeps_its_start_states_past_a_block_of_resets(how):
    """The batched env hands out start states from blocks drawn ``StartDraws.BLOCK`` resets at a
    time; a copy's blocks are its own arrays, so a sub-env that draws its next block after the copy
    must start its episodes where the original's would (a copied view of the blocks went stale)."""
    from safe_suite.envs.vector import StartDraws

    original = make("SafeCartPole-v0", vector=True)
    actions = sample_actions(original.action_space, 3 * StartDraws.BLOCK * 30, seed=2)  # about 20 steps an episode
    original.reset(seed=3)
    rollout(original, actions[:WARMUP_STEPS], vector=True)
    clone = COPIES[how](original)
    clone_rows = rollout(clone, actions[WARMUP_STEPS:], vector=True)
    original_rows = rollout(original, actions[WARMUP_STEPS:], vector=True)
    assert_same_rows(clone_rows, original_rows)
    obs_width = NUM_ENVS * 4 + NUM_ENVS  # observations and rewards, then terminations and truncations
    ended = sum(row[obs_width:obs_width + 2 * NUM_ENVS].sum() for row in original_rows)
    assert ended >= 2 * StartDraws.BLOCK * NUM_ENVS  # every sub-env drew blocks after the copy


@pytest.mark.parametrize("how", COPIES)
def test_a_copy_of_a_rendering_env_renders_its_own_state(how):
    env = gymnasium.make("SafeCartPole-v0", render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    clone = COPIES[how](env)
    np.testing.assert_array_equal(clone.render(), frame)
    clone.unwrapped.set_state([1.8, 0.0], [0.0, 0.0])
    assert not np.array_equal(clone.render(), frame)
    np.testing.assert_array_equal(env.render(), frame)  # the original did not move
    clone.close()
    env.close()


def test_a_pickled_env_holds_one_model_and_is_small():
    env = gymnasium.make("SafeCartPole-v0").unwrapped
    clone = pickle.loads(pickle.dumps(env))
    assert clone.data.model is clone.model and clone.model is not env.model
    assert len(pickle.dumps(env)) < 1 << 20  # 10 MB before: model and skybox twice


# --- bad input: set_state ---------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("field", ["qpos", "qvel"])
@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_set_state_rejects_non_finite_values_naming_the_input(env_id, field, bad):
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    before = np.concatenate([env.data.qpos, env.data.qvel])
    state = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy()}
    state[field][-1] = bad
    with pytest.raises(ValueError) as error:
        env.set_state(**state)
    message = str(error.value)
    assert field in message and "finite" in message and "\n" not in message
    np.testing.assert_array_equal(np.concatenate([env.data.qpos, env.data.qvel]), before)  # nothing written


@pytest.mark.parametrize("bad", [np.nan, np.inf], ids=["nan", "inf"])
@pytest.mark.parametrize("field", ["qpos", "qvel"])
@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_vector_set_state_rejects_non_finite_values_naming_the_input(env_id, field, bad):
    model = gymnasium.make(env_id).unwrapped.model
    env = make(env_id, vector=True)
    env.reset(seed=0)
    state = {"qpos": np.zeros((NUM_ENVS, model.nq)), "qvel": np.zeros((NUM_ENVS, model.nv))}
    state[field][1, -1] = bad
    with pytest.raises(ValueError) as error:
        env.set_state(**state)
    message = str(error.value)
    assert field in message and "finite" in message and "\n" not in message


@pytest.mark.parametrize("vector", [False, True], ids=["single", "vector"])
@pytest.mark.parametrize("qpos", [["0.1", "0.2"], [0.1 + 1j, 0.2], [True, False], [0.1, None]], ids=repr)
def test_set_state_rejects_values_that_are_not_real_numbers(qpos, vector):
    env = make("SafeCartPole-v0", vector)
    env.reset(seed=0)
    qvel = [0.0, 0.0]
    if vector:
        qpos, qvel = [qpos] * NUM_ENVS, [qvel] * NUM_ENVS
    with pytest.raises(ValueError, match="qpos") as error:
        env.unwrapped.set_state(qpos, qvel)
    assert "real numbers" in str(error.value) and "\n" not in str(error.value)


# --- bad input: actions -----------------------------------------------------------------------

# Kinds of bad action, each built for the space at hand; "float" / "nan" were refused before and
# are here to hold their messages to one line.
BAD_ACTION_KINDS = ["complex", "complex array", "str", "str array", "None", "bool", "bool array", "float or nan"]


def bad_action(space: gymnasium.Space, kind: str):
    """One action of ``kind`` for a single env's ``space``, of the space's shape where it has one."""
    if isinstance(space, spaces.Discrete):
        return {
            "complex": 1 + 2j, "complex array": np.array([0.5 + 1j]), "str": "1", "str array": np.array(["a"]),
            "None": None, "bool": True, "bool array": np.array([True]), "float or nan": 1.0,
        }[kind]
    shape = space.shape
    return {
        "complex": 1 + 2j, "complex array": np.full(shape, 0.5 + 1j), "str": "1", "str array": np.full(shape, "1"),
        "None": None, "bool": True, "bool array": np.full(shape, True), "float or nan": np.full(shape, np.nan),
    }[kind]


def bad_batched_action(space: gymnasium.Space, kind: str):
    """A batch of ``NUM_ENVS`` actions of ``kind`` for a single env's ``space``."""
    if isinstance(space, spaces.Discrete):
        shape: tuple[int, ...] = (NUM_ENVS,)
        values = {"complex": 1 + 2j, "str": "1", "bool": True, "float or nan": 1.0}
    else:
        shape = (NUM_ENVS, *space.shape)
        values = {"complex": 0.5 + 1j, "str": "1", "bool": True, "float or nan": np.nan}
    if kind == "None":
        return None
    return np.full(shape, values[kind.removesuffix(" array")])


@pytest.mark.parametrize("kind", BAD_ACTION_KINDS)
@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_bad_actions_raise_one_line_value_error_naming_action_and_space(env_id, kind):
    env = gymnasium.make(env_id).unwrapped
    env.reset(seed=0)
    action = bad_action(env.action_space, kind)
    with pytest.raises(ValueError) as error:
        env.step(action)
    message = str(error.value)
    assert quoted(action) in message and str(env.action_space) in message and "\n" not in message


@pytest.mark.parametrize("kind", sorted({kind.removesuffix(" array") for kind in BAD_ACTION_KINDS}))
@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_bad_batched_actions_raise_one_line_value_error_naming_actions_and_space(env_id, kind):
    env = make(env_id, vector=True)
    env.reset(seed=0)
    actions = bad_batched_action(env.single_action_space, kind)
    with pytest.raises(ValueError) as error:
        env.step(actions)
    message = str(error.value)
    assert quoted(actions) in message and str(env.action_space) in message and "\n" not in message


@pytest.mark.parametrize("action", [[0.5], np.array([0.5]), np.array([0.5], np.float32), np.array([1]), [1]], ids=repr)
def test_real_box_actions_of_any_float_or_integer_dtype_are_accepted(action):
    env = gymnasium.make("SafeCartPoleContinuous-v0").unwrapped
    reference = gymnasium.make("SafeCartPoleContinuous-v0").unwrapped
    env.reset(seed=0)
    reference.reset(seed=0)
    obs = env.step(action)[0]
    np.testing.assert_array_equal(obs, reference.step(np.array([float(np.asarray(action)[0])]))[0])


# --- memory -----------------------------------------------------------------------------------

MODEL_BUDGET = 1 << 20  # bytes of one env's model (mj_sizeModel); the "at most 1 MB per env"
SUITE_TEXTURE_BUDGET = 64 << 10  # bytes of texels in the suite's own models (4.9 MB with a 512 px skybox)


@pytest.mark.parametrize("env_id", safe_suite.ENV_IDS)
def test_an_envs_model_takes_at_most_one_megabyte(env_id):
    model = gymnasium.make(env_id).unwrapped.model
    assert mujoco.mj_sizeModel(model) <= MODEL_BUDGET


@pytest.mark.parametrize("filename", ["cartpole.xml", "acrobot.xml"])
def test_the_suite_models_keep_small_textures_and_a_small_arena(filename):
    model = load_model(filename)
    assert model.ntexdata <= SUITE_TEXTURE_BUDGET
    # Each MjData allocates the arena (13 MB by default); these tasks use < 1 KB of it.
    assert model.narena <= 64 << 10


def test_the_batched_env_holds_one_small_model():
    env = make("SafeCartPole-v0", vector=True)
    assert mujoco.mj_sizeModel(env.model) <= MODEL_BUDGET
    assert env.model.ntexdata <= SUITE_TEXTURE_BUDGET


def test_the_small_skybox_still_draws_the_sky_gradient():
    env = gymnasium.make("SafeAcrobot-v0", render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render().astype(int)
    env.close()
    top, bottom = frame[0].mean(axis=0), frame[-1].mean(axis=0)
    assert top[2] > top[0] + 40  # blue above (rgb1 = 0.55 0.7 0.9)
    assert bottom.sum() > top.sum() + 30  # lighter towards the horizon (rgb2 = 0.95 0.97 1)


# --- rendering --------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["SafeCartPole-v0", "SafeAcrobot-v0"])
def test_a_frame_right_after_reset_is_seen_from_the_named_camera(env_id):
    # After reset, MjData's camera poses were zero: the frame was taken from inside the scene.
    fresh = gymnasium.make(env_id, render_mode="rgb_array", width=160, height=120)
    forwarded = gymnasium.make(env_id, render_mode="rgb_array", width=160, height=120)
    fresh.reset(seed=0)
    forwarded.reset(seed=0)
    data = forwarded.unwrapped.data
    forwarded.unwrapped.set_state(data.qpos.copy(), data.qvel.copy())  # runs mj_forward
    np.testing.assert_array_equal(fresh.render(), forwarded.render())
    fresh.close()
    forwarded.close()


def test_rendering_leaves_the_envs_mjdata_untouched():
    env = gymnasium.make("SafeCartPole-v0", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    env.step(1)
    data = env.unwrapped.data
    before = {name: getattr(data, name).copy() for name in ("qpos", "qvel", "xpos", "xmat", "cam_xpos", "qacc")}
    env.render()
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(data, name), value, err_msg=name)
    env.close()
