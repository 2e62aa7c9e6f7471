"""The training loop shared by every algorithm: batches, critics, one policy step, the run folder.

One iteration (Algorithm 1 of the CRPO paper, with TRPO as the inner optimiser):

1. collect ``steps_per_iteration`` env steps with the current policy (``rollout.collect_rollout``);
2. policy evaluation (line 3): GAE of the reward and of every cost with its own critic, then fit the
   critics on the GAE targets;
3. constraint estimation (line 4): J_i from the batch, by default the mean undiscounted cost of the
   episodes the batch finished;
4. the weighting rule (TRPO: reward; CRPO: lines 5-10; PDO: dual ascent; TRPO-PID: a PID controller;
   PPO-Lag: Adam on the multipliers) picks the advantage weights, and the policy step follows them
   (the TRPO step, PPO-clip epochs, or CPO's constrained step, which takes the constraints itself).
   ``algos.registry`` says which rule and step an ``--algo`` is; this loop names no algorithm;
5. checkpoint.pt gets the whole state (the commit point), then metrics.csv its row (``algos.run_folder``
   owns these files and their guarantees: fingerprint, lock, checksum, atomic writes).

Everything random in iteration t is seeded from (seed, t): the env resets, the action noise, the
critic minibatches, CRPO's draws. With the checkpointed state that makes a resumed run identical to
an uninterrupted one.

A run folder holds ``config.json``, ``run.json``, ``metrics.csv``, ``checkpoint.pt`` and, for CRPO,
``policy_out.pt`` (w_out, uniform over N_0); see ``algos.run_folder``.
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Protocol, Sequence

import numpy as np
import torch

from algos.config import ConfigError, TrainConfig, default_dual_lr, default_num_envs, with_settings
from algos.core import PolicyBatch, PolicyStep, StepContext, StepTarget, WeightingRule, standardize
from algos.fast.critic_fit import fit_critics
from algos.networks import CriticEnsemble, ObservationNormalizer, Policy, make_policy
from algos.registry import algorithm
from algos.rollout import EpisodeTrace, Rollout, collect_rollout, compute_gae, episode_trace
from algos.run_folder import CHECKPOINT, RunFolder, config_differences, config_from_data, save_torch_file

CHECKPOINT_FORMAT = 2
"""Format 2: the file carries its sha256 (``algos.run_folder``); format 1 files are refused."""


class Recorder(Protocol):
    """What the loop tells an optional recorder (e.g. rerun); the loop never imports one itself."""

    def wants_episode(self, iteration: int) -> bool:
        """Whether to receive one finished episode of this iteration's batch."""
        ...

    def on_episode(self, iteration: int, episode: EpisodeTrace) -> None:
        """The first episode sub-env 0 finished in the iteration (raw states, actions, signals)."""
        ...

    def on_iteration(self, iteration: int, metrics: Mapping[str, float | str]) -> None:
        """The iteration's metrics.csv row."""
        ...


class TrainingError(RuntimeError):
    """A run that cannot start or go on; the message says what to do."""


class NonFiniteError(TrainingError):
    """A NaN or inf in a loss, an advantage, a batch or a parameter."""


@dataclass
class TrainResult:
    out_dir: Path
    iterations: int
    """Iterations completed in the folder (including earlier sessions when resumed)."""
    env_steps: int
    rollout_seconds: float = 0.0
    """Time collecting batches in this session."""
    update_seconds: float = 0.0
    """Time in GAE, critic fits, estimates and policy steps in this session."""
    io_seconds: float = 0.0
    """Time writing metrics.csv and checkpoints in this session."""
    session_iterations: int = 0
    """Iterations run in this session."""
    session_env_steps: int = 0
    """Env steps collected in this session."""
    last_metrics: dict = field(default_factory=dict)
    cost_names: tuple[str, ...] = ()
    cost_limits: tuple[float, ...] = ()

    @property
    def seconds(self) -> float:
        return self.rollout_seconds + self.update_seconds + self.io_seconds

    @property
    def steps_per_second(self) -> float:
        """End-to-end env steps per second of this session (rollout + update + writing)."""
        return self.session_env_steps / self.seconds if self.seconds > 0 else float("nan")


@dataclass
class TrainingState:
    """Everything a checkpoint holds besides the config."""

    policy: Policy
    critics: CriticEnsemble
    critic_optimizer: torch.optim.Optimizer
    normalizer: ObservationNormalizer
    weighting: WeightingRule  # the algorithm's rule (algos.registry)
    step: PolicyStep  # the algorithm's policy step, with its own state (PPO: the policy's Adam)
    iterations_done: int = 0
    wall_time: float = 0.0
    output_policy: Optional[dict] = None  # CRPO's w_out bundle
    metrics: list = field(default_factory=list)


# --- env and config ------------------------------------------------------------------------------------


def make_vector_env(env_id: str, num_envs: int, cost_limits: Optional[tuple[float, ...]],
                    threads: int = 1):
    """The batched vector env of ``env_id`` with SAME_STEP autoreset (see rollout.py), on ``threads`` MuJoCo threads."""
    import gymnasium

    kwargs = {} if cost_limits is None else {"cost_limits": tuple(cost_limits)}
    max_episode_steps(env_id)  # a clear error for an unknown id
    try:
        return gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                                  autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP, nthread=threads,
                                  **kwargs)
    except ValueError as error:
        raise ConfigError(f"cannot make {env_id}: {error}") from None


def max_episode_steps(env_id: str) -> Optional[int]:
    """The registered time limit of ``env_id``; ConfigError for an id that is not registered."""
    import gymnasium

    import safe_suite  # registers the ids

    module, _, bare = env_id.rpartition(":")
    try:
        if module and module != "safe_suite":
            import importlib

            importlib.import_module(module)  # a module:Id the user typed (see check_env_id)
        return gymnasium.spec(bare).max_episode_steps
    except (gymnasium.error.Error, ImportError):
        raise ConfigError(f"unknown env {env_id!r}; expected one of {', '.join(safe_suite.ENV_IDS)}") from None


def check_env_id(env_id: str) -> str:
    """``env_id`` as typed on the command line, when it names a constrained task; else ConfigError.

    The suite's ids (with or without ``safe_suite:``) are accepted; ``module:Id`` imports ``module``,
    as ``gymnasium.make`` would (the user typed it), and is accepted when ``Id`` then has a vector
    entry point and its env reports ``cost_names`` and ``cost_limits``. Ids read from files go
    through ``run_folder.check_suite_env_id`` instead, which never imports.
    """
    import importlib

    import gymnasium

    import safe_suite

    bare = env_id.split(":")[-1]
    expected = (f"expected one of {', '.join(safe_suite.ENV_IDS)} or a navigation id such as SafePointGoal1-v0 "
                f"(safe-suite envs lists them all)")
    if bare in safe_suite.ALL_ENV_IDS and env_id in (bare, f"safe_suite:{bare}"):
        return env_id
    if ":" in env_id:
        module = env_id.split(":")[0]
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ConfigError(f"env {env_id!r}: cannot import {module!r} ({error}); {expected}") from None
        spec = gymnasium.registry.get(bare)
        if spec is not None and spec.vector_entry_point is not None:
            try:
                env_costs(bare, None)
                return env_id
            except (ConfigError, AttributeError):
                pass
        raise ConfigError(f"env {env_id!r} is not a constrained task with a vector entry point and "
                          f"cost_names / cost_limits; {expected}")
    raise ConfigError(f"unknown env {env_id!r}; {expected} (or module:Id of a constrained task)")


def resolve_num_envs(config: TrainConfig) -> TrainConfig:
    """Fill num_envs when unset (the most sub-envs that each run one full-length episode)."""
    if config.num_envs is not None:
        return config
    num_envs = default_num_envs(config.steps_per_iteration, max_episode_steps(config.env_id))
    return with_settings(config, num_envs=num_envs)


def env_costs(env_id: str, cost_limits: Optional[Sequence[float]]) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """The cost names of ``env_id`` and the limits a run uses (``cost_limits``, else the env's defaults)."""
    import gymnasium

    import safe_suite  # noqa: F401  (registers the ids)

    kwargs = {} if cost_limits is None else {"cost_limits": tuple(cost_limits)}
    try:
        env = gymnasium.make(env_id, **kwargs)
    except (ValueError, TypeError, gymnasium.error.Error) as error:
        raise ConfigError(f"cannot make {env_id}: {error}") from None
    try:
        task = env.unwrapped
        return tuple(task.cost_names), tuple(float(d) for d in task.cost_limits)
    finally:
        env.close()


def resolve_config(config: TrainConfig, venv) -> TrainConfig:
    """Fill the env-dependent defaults (cost limits, PDO dual step) and check the batch shape."""
    return _resolve(config, tuple(venv.cost_names), tuple(float(d) for d in venv.cost_limits), venv.num_envs)


def resolve_run_config(config: TrainConfig) -> TrainConfig:
    """The config ``train`` records in ``config.json``, every default filled, without a vector env.

    ``safe-suite bench`` compares it with a run folder's before training anything.
    """
    config = resolve_num_envs(config.validate())
    names, limits = env_costs(config.env_id, config.cost_limits)
    return _resolve(config, names, limits, int(config.num_envs or 1))


def _resolve(config: TrainConfig, cost_names: tuple[str, ...], default_limits: tuple[float, ...],
             num_envs: int) -> TrainConfig:
    num_costs = len(cost_names)
    if config.cost_limits is not None and len(config.cost_limits) != num_costs:
        raise ConfigError(f"cost_limits needs {num_costs} values ({', '.join(cost_names)}), "
                          f"got {len(config.cost_limits)}")
    dual_lr = config.dual_lr if config.dual_lr is not None else default_dual_lr(config.env_id)
    resolved = with_settings(config, cost_limits=default_limits, dual_lr=dual_lr)
    needs_episodes = algorithm(config.algo).estimate(config) == "episodes"
    max_steps = max_episode_steps(config.env_id)
    steps_per_env = config.steps_per_iteration // num_envs
    if needs_episodes and max_steps is not None and steps_per_env < max_steps:
        raise ConfigError(
            f"each of the {num_envs} sub-envs runs {steps_per_env} steps an iteration, fewer than "
            f"{config.env_id}'s episode limit of {max_steps}, so no episode is sure to finish and J_i "
            f"cannot be estimated; raise steps_per_iteration to >= {max_steps * num_envs} or "
            f"lower num_envs")
    return resolved


def build_state(config: TrainConfig, venv) -> TrainingState:
    """Fresh networks (initialised from ``config.seed``), optimiser, normaliser and weighting rule."""
    torch.manual_seed(config.seed)
    obs_dim = int(np.prod(venv.single_observation_space.shape))
    policy = make_policy(venv.single_observation_space, venv.single_action_space,
                         config.hidden_sizes, config.initial_log_std)
    num_costs = len(venv.cost_names)
    critics = CriticEnsemble(obs_dim, 1 + num_costs, config.hidden_sizes)
    optimizer = torch.optim.Adam(critics.parameters(), lr=config.critic_lr)
    normalizer = ObservationNormalizer(obs_dim, enabled=config.normalize_observations)
    limits = np.asarray(config.cost_limits, dtype=np.float64)
    parts = algorithm(config.algo)
    weighting = parts.rule(config, tuple(venv.cost_names), limits)
    step = parts.step(config, policy, tuple(venv.cost_names))
    return TrainingState(policy, critics, optimizer, normalizer, weighting, step)


def iteration_randomness(seed: int, iteration: int) -> tuple[int, torch.Generator, np.random.Generator]:
    """Env reset seed, torch generator (actions, minibatches) and numpy generator (CRPO) of one iteration."""
    env_seed, torch_seed, numpy_seed = np.random.SeedSequence([seed, iteration]).generate_state(3)
    return (int(env_seed), torch.Generator().manual_seed(int(torch_seed)),
            np.random.default_rng(int(numpy_seed)))


# --- one iteration ---------------------------------------------------------------------------------------


def _require_finite(iteration: int, quantity: str, value: Any) -> None:
    array = value.detach().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    if not np.all(np.isfinite(array)):
        raise NonFiniteError(f"iteration {iteration}: {quantity} is not finite (NaN or inf)")


def _critic_values(critics: CriticEnsemble, observations: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        flat = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32)).reshape(-1, observations.shape[-1])
        return critics(flat).double().numpy().reshape(*observations.shape[:-1], -1)


def advantages_and_targets(config: TrainConfig, critics: CriticEnsemble,
                           normalizer: ObservationNormalizer, rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """GAE of every signal (T, N, K) and the critics' regression targets (T, N, K)."""
    num_signals = rollout.signals.shape[-1]
    all_obs = np.concatenate([rollout.observations, rollout.last_observations[None]], axis=0)
    values = _critic_values(critics, all_obs)  # (T + 1, N, K)
    next_values = values[1:].copy()
    truncated = rollout.truncations
    if truncated.any():
        # A truncated episode continues in expectation: bootstrap with V(final_obs).
        final = normalizer.normalize(rollout.final_observations[truncated])
        next_values[truncated] = _critic_values(critics, final)
    gammas = np.array([config.gamma] + [config.resolved_cost_gamma] * (num_signals - 1))
    lambdas = np.array([config.gae_lambda] + [config.resolved_cost_gae_lambda] * (num_signals - 1))
    return compute_gae(rollout.signals, values[:-1], next_values, rollout.terminations,
                       rollout.dones, gammas, lambdas)


def run_iteration(config: TrainConfig, state: TrainingState, venv, iteration: int,
                  recorder: Optional[Recorder] = None) -> tuple[dict, Rollout, float, float]:
    """One iteration; returns the metrics row, the batch, and the rollout / update seconds."""
    env_seed, generator, rng = iteration_randomness(config.seed, iteration)
    steps_per_env = config.steps_per_iteration // config.num_envs
    start = time.perf_counter()
    rollout = collect_rollout(venv, state.policy, state.normalizer, steps_per_env, env_seed, generator)
    rollout_seconds = time.perf_counter() - start
    try:
        row, update_seconds = _learn(config, state, venv, iteration, rollout, generator, rng)
    except NonFiniteError as error:
        error.rollout = rollout  # type: ignore[attr-defined]  # kept for the failure dump
        raise
    if recorder is not None and recorder.wants_episode(iteration + 1):
        trace = episode_trace(rollout)
        if trace is not None:
            recorder.on_episode(iteration + 1, trace)
    return row, rollout, rollout_seconds, update_seconds


def _learn(config: TrainConfig, state: TrainingState, venv, iteration: int, rollout: Rollout,
           generator: torch.Generator, rng: np.random.Generator) -> tuple[dict, float]:
    """Lines 3-10 of Algorithm 1 on one batch, and the metrics row."""
    update_start = time.perf_counter()
    number = iteration + 1  # iterations are counted from 1 in metrics.csv and in messages
    _require_finite(number, "the batch's rewards or costs", rollout.signals)
    _require_finite(number, "the batch's observations", rollout.raw_observations)

    # Line 3, policy evaluation: GAE with the critics of w_t, then fit them on this batch.
    advantages, targets = advantages_and_targets(config, state.critics, state.normalizer, rollout)
    _require_finite(number, "the advantages (GAE)", advantages)
    num_signals = advantages.shape[-1]
    observations = torch.from_numpy(rollout.observations.reshape(-1, rollout.observations.shape[-1]))
    targets_flat = torch.from_numpy(targets.reshape(-1, num_signals).astype(np.float32))
    critic_loss = fit_critics(state.critics, state.critic_optimizer, observations, targets_flat,
                              config.critic_epochs, config.critic_minibatch, generator)
    _require_finite(number, "the critic loss", critic_loss)
    _require_finite(number, "the critic parameters", torch.cat([p.reshape(-1) for p in state.critics.parameters()]))

    # Line 4, constraint estimation.
    episodes = rollout.episodes
    episode_costs = episodes.costs.mean(0) if len(episodes.returns) else np.full(num_signals - 1, np.nan)
    estimate = algorithm(config.algo).estimate(config)
    if estimate == "critic":
        # J_i ~ mean over the batch's start states of the (freshly fitted) cost critic: the paper's
        # sum_j rho_j Q_i(s_j, a_j) with s_j ~ xi, a_j ~ pi, rho_j = 1 / |B|. Discounted with cost_gamma.
        estimates = _critic_values(state.critics, rollout.episode_starts()).mean(0)[1:]
    else:
        estimates = episode_costs
    if estimate is not None:  # a rule that reads no estimate (TRPO's) runs on batches that finish no episode
        _require_finite(number, "the constraint estimates J_i", estimates)

    # Lines 5-10 (CRPO), dual ascent (PDO) or the reward (TRPO): which advantage the step follows.
    target: StepTarget = state.weighting.target(estimates, rng)
    if target.keep_as_output:
        state.output_policy = policy_bundle(config, state, number)

    flat_advantages = advantages.reshape(-1, num_signals)
    columns = slice(None) if state.step.standardizes_cost_advantages else slice(0, 1)
    context = StepContext(estimates, np.asarray(config.cost_limits, dtype=np.float64), flat_advantages,
                          len(episodes.returns), generator)
    flat_advantages = standardize(flat_advantages, columns)
    actions = torch.from_numpy(rollout.actions.reshape(observations.shape[0], *rollout.actions.shape[2:]))
    batch = PolicyBatch(observations, actions, torch.from_numpy(flat_advantages.astype(np.float32)))
    info = state.step.step(batch, target, context)
    _require_finite(number, "the policy surrogate loss", info.surrogate)
    _require_finite(number, "the policy parameters",
                    torch.cat([p.reshape(-1) for p in state.policy.parameters()]))
    state.normalizer.update(rollout.raw_observations)
    update_seconds = time.perf_counter() - update_start

    row: dict[str, Any] = {
        "iteration": iteration + 1,
        "env_steps": (iteration + 1) * config.steps_per_iteration,
        "wall_time": 0.0,  # filled by the loop
        "return": float(episodes.returns.mean()) if len(episodes.returns) else float("nan"),
    }
    for name, value in zip(venv.cost_names, episode_costs):
        row[f"cost_{name}"] = float(value)
    row.update(state.weighting.columns())
    row.update(state.step.columns())
    if estimate == "critic":
        for name, value in zip(venv.cost_names, estimates):
            row[f"estimate_{name}"] = float(value)
    row.update({
        "episodes": int(len(episodes.returns)),
        "episode_length": float(episodes.lengths.mean()) if len(episodes.lengths) else float("nan"),
        "terminated_fraction": float(episodes.terminated.mean()) if len(episodes.lengths) else float("nan"),
        "kl": info.kl,
        "step_fraction": getattr(info, "step_fraction", float("nan")),  # PPO has no line search
        "critic_loss": critic_loss,
    })
    return row, update_seconds


# --- checkpoints (the files themselves: algos.run_folder) ------------------------------------------------


def _normalizer_state(normalizer: ObservationNormalizer) -> dict:
    state = normalizer.state_dict()
    return {"enabled": state["enabled"], "mean": torch.from_numpy(state["mean"]),
            "var": torch.from_numpy(state["var"]), "count": state["count"]}


def _load_normalizer(normalizer: ObservationNormalizer, state: dict) -> None:
    normalizer.load_state_dict({"enabled": state["enabled"], "mean": state["mean"].numpy(),
                                "var": state["var"].numpy(), "count": state["count"]})


def policy_bundle(config: TrainConfig, state: TrainingState, iteration: int) -> dict:
    """A policy as saved on its own (policy_out.pt): enough for ``safe-suite eval``.

    ``iteration`` is the metrics.csv row whose batch evaluated this policy (w_t before that row's step).
    """
    return {"kind": "policy", "config": config.to_json_dict(), "iteration": iteration,
            "policy": copy.deepcopy(state.policy.state_dict()),
            "normalizer": _normalizer_state(state.normalizer)}


def checkpoint_dict(config: TrainConfig, state: TrainingState) -> dict:
    """Everything checkpoint.pt holds: the config and the whole training state."""
    return {
        "kind": "checkpoint",
        "format": CHECKPOINT_FORMAT,
        "config": config.to_json_dict(),
        "iterations_done": state.iterations_done,
        "wall_time": state.wall_time,
        "policy": state.policy.state_dict(),
        "critics": state.critics.state_dict(),
        "critic_optimizer": state.critic_optimizer.state_dict(),
        "normalizer": _normalizer_state(state.normalizer),
        "weighting": state.weighting.state_dict(),
        "output_policy": state.output_policy,
        "policy_optimizer": state.step.state_dict(),  # the step's own state (PPO's Adam), the key of format 2
        "metrics": state.metrics,
    }


def restore_state(state: TrainingState, checkpoint: dict) -> None:
    state.policy.load_state_dict(checkpoint["policy"])
    state.critics.load_state_dict(checkpoint["critics"])
    state.critic_optimizer.load_state_dict(checkpoint["critic_optimizer"])
    _load_normalizer(state.normalizer, checkpoint["normalizer"])
    state.weighting.load_state_dict(checkpoint["weighting"])
    state.iterations_done = int(checkpoint["iterations_done"])
    state.wall_time = float(checkpoint["wall_time"])
    state.output_policy = checkpoint["output_policy"]
    state.step.load_state_dict(checkpoint["policy_optimizer"])
    state.metrics = list(checkpoint["metrics"])


def _save_failure(out_dir: Path, iteration: int, quantity: str, state: TrainingState,
                  rollout: Optional[Rollout]) -> Path:
    path = out_dir / f"nonfinite_iteration_{iteration + 1}.pt"
    dump: dict[str, Any] = {
        "iteration": iteration + 1,
        "error": quantity,
        "policy_after": state.policy.state_dict(),
        "critics_after": state.critics.state_dict(),
        "normalizer": _normalizer_state(state.normalizer),
    }
    if rollout is not None:
        dump["batch"] = {name: torch.from_numpy(np.ascontiguousarray(getattr(rollout, name)))
                         for name in ("observations", "raw_observations", "actions", "signals",
                                      "terminations", "truncations", "final_observations")}
    save_torch_file(path, dump)
    return path


# --- the loop ---------------------------------------------------------------------------------------------


def train(config: TrainConfig, out_dir: str | os.PathLike, resume: bool = False,
          recorder: Optional[Recorder] = None, progress: bool = True) -> TrainResult:
    """Train ``config`` into the run folder ``out_dir`` (continuing its checkpoint when ``resume``).

    The folder is locked for the whole call (``run_folder.FolderLocked`` if another command holds
    it). Resuming a run with a higher ``iterations`` extends it; any other change of settings is a
    TrainingError naming the keys. A corrupted checkpoint is ``run_folder.CorruptFile``; a file
    that cannot be written, ``run_folder.RunFolderError``.
    """
    config = resolve_num_envs(config.validate())
    folder = RunFolder(out_dir)
    with folder.lock():
        torch.set_num_threads(config.torch_threads)
        venv = make_vector_env(config.env_id, config.num_envs, config.cost_limits, config.env_threads)
        try:
            config = resolve_config(config, venv)
            state = build_state(config, venv)
            if folder.has_checkpoint():
                if not resume:
                    raise TrainingError(f"{folder.path} already holds a run ({CHECKPOINT}); pass --resume to "
                                        f"continue it or choose another --out")
                checkpoint = folder.load_checkpoint()
                stored = config_from_data(checkpoint.get("config"), str(folder.checkpoint_path))
                differences = config_differences(stored, config, int(checkpoint["iterations_done"]))
                if differences:
                    raise TrainingError(f"{folder.path} holds a run with other settings: {'; '.join(differences)}; "
                                        f"resume with the same settings or choose another --out")
                restore_state(state, checkpoint)
            manifest = folder.start(config)
            if state.iterations_done == 0 and not folder.has_checkpoint():
                folder.commit(checkpoint_dict(config, state), None, write_output_policy=False)
            else:  # the checkpoint is the commit point: what follows from it is rewritten from it
                folder.write_derived(state.metrics, state.output_policy)
            result = _loop(config, state, venv, folder, recorder, progress)
            if state.iterations_done >= config.iterations:
                folder.finish(manifest, config.iterations)
            return result
        finally:
            venv.close()


def _loop(config: TrainConfig, state: TrainingState, venv, folder: RunFolder, recorder: Optional[Recorder],
          progress: bool) -> TrainResult:
    from tqdm import tqdm

    cost_names = tuple(venv.cost_names)
    result = TrainResult(folder.path, state.iterations_done, state.iterations_done * config.steps_per_iteration,
                         cost_names=cost_names, cost_limits=tuple(config.cost_limits or ()))
    if state.metrics:
        result.last_metrics = dict(state.metrics[-1])
    bar = tqdm(total=config.iterations, initial=state.iterations_done, disable=not progress,
               desc=f"{config.algo} {config.env_id} seed {config.seed}", unit="it", dynamic_ncols=True)
    try:
        for iteration in range(state.iterations_done, config.iterations):
            started = time.perf_counter()
            try:
                row, _, rollout_seconds, update_seconds = run_iteration(
                    config, state, venv, iteration, recorder)
            except NonFiniteError as error:
                path = _save_failure(folder.path, iteration, str(error), state, getattr(error, "rollout", None))
                raise NonFiniteError(f"{error}; the state before it is in {folder.checkpoint_path}, the "
                                     f"state after it in {path}") from None
            io_start = time.perf_counter()
            state.wall_time += io_start - started
            row["wall_time"] = round(state.wall_time, 3)
            state.metrics.append(row)
            state.iterations_done = iteration + 1
            new_output = state.output_policy is not None and state.output_policy["iteration"] == iteration + 1
            folder.commit(checkpoint_dict(config, state), state.output_policy, write_output_policy=new_output)
            io_seconds = time.perf_counter() - io_start
            state.wall_time += io_seconds
            result.rollout_seconds += rollout_seconds
            result.update_seconds += update_seconds
            result.io_seconds += io_seconds
            result.session_iterations += 1
            result.session_env_steps += config.steps_per_iteration
            result.iterations = state.iterations_done
            result.env_steps = row["env_steps"]
            result.last_metrics = row
            if recorder is not None:
                recorder.on_iteration(iteration + 1, row)
            postfix = {"return": f"{row['return']:.1f}"}
            postfix.update({name: f"{row[f'cost_{name}']:.1f}" for name in cost_names})
            if "crpo_target" in row:
                postfix["target"] = row["crpo_target"]
            bar.set_postfix(postfix, refresh=False)
            bar.update(1)
    finally:
        bar.close()
    return result


def format_summary(result: TrainResult) -> str:
    """The closing lines of ``safe-suite train``: last metrics and where the time went."""
    lines = []
    m = result.last_metrics
    if m:
        costs = ", ".join(f"cost{'' if name == 'cost' else ' ' + name} {float(m[f'cost_{name}']):.1f} (limit {limit:g})"
                          for name, limit in zip(result.cost_names, result.cost_limits))
        lines.append(f"iteration {m['iteration']}: return {float(m['return']):.1f}, {costs}")
    total = result.seconds
    if result.session_iterations and total > 0:
        lines.append(
            f"{result.session_env_steps} env steps in {total:.1f} s = {result.steps_per_second:,.0f} "
            f"env steps/s end to end "
            f"(rollout {result.rollout_seconds:.1f} s {100 * result.rollout_seconds / total:.0f}%, "
            f"update {result.update_seconds:.1f} s {100 * result.update_seconds / total:.0f}%, "
            f"checkpoints and metrics {result.io_seconds:.1f} s {100 * result.io_seconds / total:.0f}%)")
    lines.append(f"run folder: {result.out_dir}")
    return "\n".join(lines)
