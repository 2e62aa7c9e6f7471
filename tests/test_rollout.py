"""GAE and the rollout's episode bookkeeping, against hand computations."""

import numpy as np
import pytest
import torch
from gymnasium import spaces

from algos.networks import CategoricalPolicy, ObservationNormalizer
from algos.rollout import collect_rollout, compute_gae, episode_trace

torch.set_num_threads(1)


def test_gae_matches_hand_computation_with_a_termination_and_a_truncation():
    """Two envs, three steps. Env 0 terminates at t=1 (no bootstrap) and restarts; env 1 is
    truncated at t=0 (bootstrapped with V(final_obs) = 5) and cut by the batch end at t=2
    (bootstrapped with V(last obs) = 7). One signal, gamma 0.9, lambda 0.5."""
    g, lam = 0.9, 0.5
    r = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    v = np.array([[10.0, 20.0], [11.0, 21.0], [12.0, 22.0]])
    # next_values: V(s_{t+1}) inside an episode; at env 0 t=1 (terminated) anything (ignored);
    # at env 1 t=0 (truncated) V(final_obs) = 5; at t=2 V(obs after batch): env0 8, env1 7.
    nv = np.array([[11.0, 5.0], [99.0, 22.0], [8.0, 7.0]])
    term = np.array([[False, False], [True, False], [False, False]])
    trunc = np.array([[False, True], [False, False], [False, False]])
    adv, ret = compute_gae(r[..., None], v[..., None], nv[..., None], term, term | trunc,
                           np.array([g]), np.array([lam]))

    # Hand computation, env 0: t=2 new episode, cut at the batch end; t=1 terminal; t=0 continues.
    d02 = 5 + g * 8 - 12
    d01 = 3 - 11  # terminated: no value after it
    d00 = 1 + g * 11 - 10
    a02, a01 = d02, d01  # t=1 ends the episode, so A_1 does not look at t=2
    a00 = d00 + g * lam * a01
    # env 1: t=0 truncated (own episode), t=1..2 a new episode cut at the batch end.
    d10 = 2 + g * 5 - 20
    d11 = 4 + g * 22 - 21
    d12 = 6 + g * 7 - 22
    a12 = d12
    a11 = d11 + g * lam * a12
    a10 = d10
    expected = np.array([[a00, a10], [a01, a11], [a02, a12]])
    np.testing.assert_allclose(adv[..., 0], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ret[..., 0], expected + v, rtol=0, atol=1e-12)


def test_gae_lambda_one_gives_discounted_return_minus_value_and_signals_are_independent():
    rng = np.random.default_rng(0)
    T, N = 6, 3
    r = rng.normal(size=(T, N, 2))
    v = rng.normal(size=(T, N, 2))
    nv = np.concatenate([v[1:], np.zeros((1, N, 2))])
    done = np.zeros((T, N), bool)
    done[-1] = True
    adv, _ = compute_gae(r, v, nv, done, done, np.array([0.9, 1.0]), np.array([1.0, 1.0]))
    for k, gamma in enumerate((0.9, 1.0)):
        discounted = np.zeros((T, N))
        running = np.zeros(N)
        for t in range(T - 1, -1, -1):
            running = r[t, :, k] + gamma * running
            discounted[t] = running
        np.testing.assert_allclose(adv[..., k], discounted - v[..., k], atol=1e-12)


class _CountingVecEnv:
    """A stand-in vector env with SAME_STEP autoreset: obs = [env index, step in episode].

    Env i's episodes last 2 + i steps; episodes of env 0 terminate, those of env 1 are truncated.
    Reward 1 a step; cost 'c' = the step index.
    """

    cost_names = ("c",)

    def __init__(self):
        self.num_envs = 2
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (2,))
        self.single_action_space = spaces.Discrete(2)
        self.step_in_episode = np.zeros(2, dtype=np.int64)

    def _obs(self):
        return np.stack([np.arange(2.0), self.step_in_episode.astype(float)], axis=1)

    def reset(self, seed=None):
        self.step_in_episode[:] = 0
        return self._obs(), {}

    def step(self, actions):
        assert actions.dtype == np.int64 and actions.shape == (2,)
        costs = self.step_in_episode.astype(float)[:, None].copy()
        self.step_in_episode += 1
        ended = self.step_in_episode >= np.array([2, 3])
        final = self._obs()
        self.step_in_episode[ended] = 0
        terminated = ended & np.array([True, False])
        truncated = ended & np.array([False, True])
        info = {"costs": costs, "cost": costs.sum(1), "final_obs": final, "_final_obs": ended}
        return self._obs(), np.ones(2), terminated, truncated, info


def test_collect_rollout_records_finished_episodes_and_final_observations():
    venv = _CountingVecEnv()
    policy = CategoricalPolicy(2, 2, (8,))
    normalizer = ObservationNormalizer(2, enabled=False)
    rollout = collect_rollout(venv, policy, normalizer, steps_per_env=7, seed=0,
                              generator=torch.Generator().manual_seed(0))
    assert rollout.observations.shape == (7, 2, 2) and rollout.signals.shape == (7, 2, 2)
    # env 0: episodes of 2 steps end at t = 1, 3, 5 (terminated); env 1: 3 steps end at t = 2, 5.
    assert np.flatnonzero(rollout.terminations[:, 0]).tolist() == [1, 3, 5]
    assert np.flatnonzero(rollout.truncations[:, 1]).tolist() == [2, 5]
    assert not rollout.truncations[:, 0].any() and not rollout.terminations[:, 1].any()
    # The truncated rows keep the last state (step 3 of env 1), not the reset observation.
    np.testing.assert_array_equal(rollout.final_observations[2, 1], [1.0, 3.0])
    np.testing.assert_array_equal(rollout.observations[3, 1], [1.0, 0.0])
    np.testing.assert_array_equal(rollout.last_observations, [[0.0, 1.0], [1.0, 1.0]])
    ep = rollout.episodes
    assert sorted(ep.lengths.tolist()) == [2, 2, 2, 3, 3]
    assert ep.returns.tolist() == ep.lengths.astype(float).tolist()
    # cost of an episode of length L: 0 + 1 + ... + (L - 1)
    assert sorted(ep.costs[:, 0].tolist()) == [1.0, 1.0, 1.0, 3.0, 3.0]
    assert ep.terminated.sum() == 3
    # Episode starts: t=0 (2 envs) + rows after each end (3 + 2) = 7 observations, all at step 0.
    starts = rollout.episode_starts()
    assert starts.shape == (7, 2) and (starts[:, 1] == 0).all()
    trace = episode_trace(rollout, 1)
    np.testing.assert_array_equal(trace.observations[:, 1], [0.0, 1.0, 2.0, 3.0])
    assert trace.rewards.shape == (3,) and not trace.terminated


def test_observation_normalizer_matches_numpy_statistics_of_all_batches():
    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=3.0, scale=s, size=(n, 4)) for s, n in ((1.0, 50), (5.0, 200), (0.1, 7))]
    normalizer = ObservationNormalizer(4)
    for b in batches:
        normalizer.update(b)
    everything = np.concatenate(batches)
    np.testing.assert_allclose(normalizer.mean, everything.mean(0), rtol=1e-12)
    np.testing.assert_allclose(normalizer.var, everything.var(0), rtol=1e-10)
    z = normalizer.normalize(everything)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-9)
    assert np.abs(z).max() <= ObservationNormalizer.CLIP


def test_collect_rollout_on_safe_cartpole_bootstraps_truncations_only():
    pytest.importorskip("safe_suite.envs.vector")
    from algos.train import make_vector_env

    venv = make_vector_env("SafeCartPole-v0", num_envs=4, cost_limits=None)
    policy = CategoricalPolicy(4, 2, (8,))
    rollout = collect_rollout(venv, policy, ObservationNormalizer(4, enabled=False), 300, seed=3,
                              generator=torch.Generator().manual_seed(0))
    # A random policy falls: every finished episode terminated before the 200-step limit.
    assert rollout.episodes.terminated.all() and (rollout.episodes.lengths < 200).all()
    assert rollout.episodes.lengths.sum() <= 4 * 300
    assert rollout.signals[..., 0].min() == 1.0  # reward +1 per step
    assert set(np.unique(rollout.signals[..., 1:])) <= {0.0, 1.0}
    venv.close()


def test_box_samples_are_clipped_for_the_env_but_kept_unclipped_in_the_batch():
    from algos.networks import GaussianPolicy
    from algos.train import make_vector_env

    class Recording:
        """The vector env, recording the actions it is given."""

        def __init__(self, venv):
            self.venv, self.given = venv, []

        def __getattr__(self, name):
            return getattr(self.venv, name)

        def step(self, actions):
            self.given.append(np.array(actions))
            return self.venv.step(actions)

    venv = Recording(make_vector_env("SafeCartPoleContinuous-v0", num_envs=2, cost_limits=None))
    policy = GaussianPolicy(4, 1, (8,), initial_log_std=1.5)  # std 4.5: most samples leave [-1, 1]
    rollout = collect_rollout(venv, policy, ObservationNormalizer(4, enabled=False), 50, seed=0,
                              generator=torch.Generator().manual_seed(0))
    given = np.stack(venv.given)
    assert np.abs(rollout.actions).max() > 1.0
    np.testing.assert_array_equal(given, np.clip(rollout.actions.astype(np.float64), -1.0, 1.0))
    venv.close()
