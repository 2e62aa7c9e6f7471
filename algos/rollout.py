"""Collecting one iteration's batch from the batched vector env, and GAE for every signal.

Data layout: time-major arrays (T, N, ...) for T steps of N sub-envs. The signals are stacked as
K = 1 + p columns: column 0 is the reward, columns 1..p the costs in ``cost_names`` order; each
signal has its own critic (``CriticEnsemble``) and its own GAE.

Episode boundaries, with Gymnasium's SAME_STEP autoreset (the row of an env that just ended already
holds the reset observation, the true last observation is in ``info["final_obs"]``):

- **terminated** (the pole fell): the episode really ends, no value after it, no bootstrap;
- **truncated** (time limit): the episode was cut, the return continues in expectation, so the
  transition is bootstrapped with V(final_obs);
- **cut by the end of the batch**: bootstrapped with V(observation after the last step), like a
  truncation.

Each iteration starts from fresh resets (``venv.reset(seed=...)``), so an iteration's batch depends
only on the policy and the seed of that iteration; this is what makes ``--resume`` exact.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import numpy as np
import torch

from algos.networks import ObservationNormalizer, Policy


class EpisodeStats(NamedTuple):
    """The episodes the batch finished (undiscounted sums), one entry per episode."""

    returns: np.ndarray  # (E,)
    costs: np.ndarray  # (E, p)
    lengths: np.ndarray  # (E,) int
    terminated: np.ndarray  # (E,) bool: ended by termination (e.g. the pole fell), not the time limit


class Rollout(NamedTuple):
    """One iteration's batch, time-major: T steps x N sub-envs."""

    observations: np.ndarray  # (T, N, obs_dim) float32, normalised: what the policy saw
    raw_observations: np.ndarray  # (T, N, obs_dim) float64, as the env returned them
    actions: np.ndarray  # (T, N) int64 for Discrete, (T, N, action_dim) float32 for Box
    signals: np.ndarray  # (T, N, 1 + p) float64: reward, then each cost
    terminations: np.ndarray  # (T, N) bool
    truncations: np.ndarray  # (T, N) bool, time-limit truncation by the env (not the batch end)
    final_observations: np.ndarray  # (T, N, obs_dim) float64 raw; valid where done (the last state)
    last_observations: np.ndarray  # (N, obs_dim) float32, normalised: after the last step
    episodes: EpisodeStats

    @property
    def dones(self) -> np.ndarray:
        return self.terminations | self.truncations

    def episode_starts(self) -> np.ndarray:
        """Normalised observations at which an episode starts: t = 0 and every reset row."""
        all_obs = np.concatenate([self.observations, self.last_observations[None]], axis=0)
        starts = np.zeros(all_obs.shape[:2], dtype=bool)
        starts[0] = True
        starts[1:] = self.dones
        return all_obs[starts]


class EpisodeTrace(NamedTuple):
    """One finished episode of a sub-env, for recorders: the states visited and what happened."""

    observations: np.ndarray  # (L + 1, obs_dim) raw: s_0 .. s_L (s_L the episode's last state)
    actions: np.ndarray  # (L, ...)
    rewards: np.ndarray  # (L,)
    costs: np.ndarray  # (L, p)
    terminated: bool


def env_actions(actions: np.ndarray, space: Any) -> np.ndarray:
    """What the env is given for the policy's ``actions``: integers for a Discrete ``space``; for a
    Box, the Gaussian's samples clipped to it (as Stable-Baselines3 does), since a MuJoCo task clamps
    its controls but charges the control cost on the action it is given. The batch keeps the
    unclipped sample: its log-probability is the policy's. ``space`` None: no clipping."""
    if np.issubdtype(actions.dtype, np.integer):
        return actions.astype(np.int64)
    if space is None:
        return actions.astype(np.float64)
    return np.clip(actions.astype(np.float64), space.low, space.high)


def collect_rollout(venv, policy: Policy, normalizer: ObservationNormalizer, steps_per_env: int,
                    seed: int, generator: torch.Generator) -> Rollout:
    """Run ``steps_per_env`` steps of every sub-env from fresh resets with the current policy."""
    num_envs = venv.num_envs
    num_costs = len(venv.cost_names)
    obs, _ = venv.reset(seed=seed)
    obs_dim = obs.shape[1]
    discrete = policy.discrete
    space = None if discrete else getattr(venv, "action_space", None)

    observations = np.empty((steps_per_env, num_envs, obs_dim), dtype=np.float32)
    raw_observations = np.empty((steps_per_env, num_envs, obs_dim), dtype=np.float64)
    final_observations = np.zeros((steps_per_env, num_envs, obs_dim), dtype=np.float64)
    signals = np.empty((steps_per_env, num_envs, 1 + num_costs), dtype=np.float64)
    terminations = np.empty((steps_per_env, num_envs), dtype=bool)
    truncations = np.empty((steps_per_env, num_envs), dtype=bool)
    actions: Optional[np.ndarray] = None

    episode_sums = np.zeros((num_envs, 1 + num_costs))
    episode_lengths = np.zeros(num_envs, dtype=np.int64)
    finished_sums, finished_lengths, finished_terminated = [], [], []

    for t in range(steps_per_env):
        raw_observations[t] = obs
        observations[t] = normalizer.normalize(obs)
        with torch.inference_mode():
            action = policy.sample(torch.from_numpy(observations[t]), generator).numpy()
        if actions is None:
            actions = np.empty((steps_per_env, *action.shape),
                               dtype=np.int64 if discrete else np.float32)
        actions[t] = action
        obs, rewards, terminated, truncated, info = venv.step(env_actions(action, space))

        signals[t, :, 0] = rewards
        signals[t, :, 1:] = info["costs"]
        terminations[t] = terminated
        truncations[t] = truncated
        episode_sums += signals[t]
        episode_lengths += 1
        done = terminated | truncated
        if done.any():
            final_observations[t][done] = np.asarray(info["final_obs"])[done]
            for i in np.flatnonzero(done):
                finished_sums.append(episode_sums[i].copy())
                finished_lengths.append(episode_lengths[i])
                finished_terminated.append(bool(terminated[i]))
            episode_sums[done] = 0.0
            episode_lengths[done] = 0

    if finished_sums:
        sums = np.asarray(finished_sums)
    else:
        sums = np.zeros((0, 1 + num_costs))
    episodes = EpisodeStats(returns=sums[:, 0], costs=sums[:, 1:],
                            lengths=np.asarray(finished_lengths, dtype=np.int64),
                            terminated=np.asarray(finished_terminated, dtype=bool))
    return Rollout(observations, raw_observations, actions, signals, terminations, truncations,
                   final_observations, normalizer.normalize(obs).astype(np.float32), episodes)


def compute_gae(signals: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                terminations: np.ndarray, dones: np.ndarray, gammas: np.ndarray,
                lambdas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al. 2016) for K signals at once.

    Arguments are time-major: ``signals``, ``values``, ``next_values`` (T, N, K); ``terminations``,
    ``dones`` (T, N) bool; ``gammas``, ``lambdas`` (K,).

    ``next_values[t]`` is the value of the state after step t: V(s_{t+1}) inside an episode,
    V(final_obs) where the env truncated, V(observation after the batch) at t = T - 1. It is ignored
    where the episode terminated. Returns the advantages and the critic targets
    (advantages + values), both (T, N, K):

        delta_t = r_t + gamma (1 - terminated_t) next_value_t - V(s_t)
        A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   A_T = 0
    """
    not_terminated = (~terminations)[..., None].astype(values.dtype)
    not_done = (~dones)[..., None].astype(values.dtype)
    deltas = signals + gammas * not_terminated * next_values - values
    decay = gammas * lambdas
    advantages = np.empty_like(values)
    running = np.zeros_like(values[0])
    for t in range(values.shape[0] - 1, -1, -1):
        running = deltas[t] + decay * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


def episode_trace(rollout: Rollout, env_index: int = 0) -> Optional[EpisodeTrace]:
    """The first episode sub-env ``env_index`` finished in the batch (None if it finished none)."""
    done_steps = np.flatnonzero(rollout.dones[:, env_index])
    if done_steps.size == 0:
        return None
    end = int(done_steps[0])
    # With SAME_STEP autoreset the row after the last step holds the next episode's reset
    # observation; the episode's own last state is the final observation.
    observations = np.concatenate([rollout.raw_observations[: end + 1, env_index],
                                   rollout.final_observations[end, env_index][None]], axis=0)
    return EpisodeTrace(observations=observations,
                        actions=rollout.actions[: end + 1, env_index],
                        rewards=rollout.signals[: end + 1, env_index, 0],
                        costs=rollout.signals[: end + 1, env_index, 1:],
                        terminated=bool(rollout.terminations[end, env_index]))
