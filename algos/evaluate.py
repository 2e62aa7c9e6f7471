"""Evaluating a saved policy (``checkpoint.pt`` or ``policy_out.pt``) on fresh episodes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from algos.config import TrainConfig
from algos.networks import ObservationNormalizer, Policy, make_policy
from algos.rollout import env_actions
from algos.run_folder import (
    CHECKPOINT,
    CONFIG,
    MANIFEST,
    METRICS,
    OUTPUT_POLICY,
    CorruptFile,
    config_from_data,
    load_torch_file,
)
from algos.train import make_vector_env


class Evaluation(NamedTuple):
    path: Path
    env_id: str
    returns: np.ndarray  # (E,)
    costs: np.ndarray  # (E, p)
    lengths: np.ndarray  # (E,)
    cost_names: tuple[str, ...]
    cost_limits: tuple[float, ...]
    deterministic: bool


RUN_FILES_NOT_POLICIES = {CONFIG: "the run's settings", METRICS: "the run's per-iteration metrics",
                          MANIFEST: "the run's manifest (its state and checksums)"}
"""A run folder's other files, by name, with what each holds (a --checkpoint naming one is told so)."""


def resolve_policy_file(path: str | os.PathLike) -> Path:
    """A file as given, or for a run folder its policy_out.pt (CRPO's w_out) else checkpoint.pt.

    A run folder's other files (config.json, metrics.csv, run.json) are refused with a CorruptFile that
    says what the file is and what eval reads instead.
    """
    candidate = Path(path)
    if candidate.name in RUN_FILES_NOT_POLICIES and candidate.is_file():
        raise CorruptFile(f"{candidate} holds {RUN_FILES_NOT_POLICIES[candidate.name]}, not a policy (not a safe-suite "
                          f"checkpoint); give the run's {CHECKPOINT} or {OUTPUT_POLICY}, or the run folder "
                          f"{candidate.parent} (its {OUTPUT_POLICY}, else {CHECKPOINT})")
    if candidate.is_dir():
        for name in (OUTPUT_POLICY, CHECKPOINT):
            if (candidate / name).exists():
                return candidate / name
        raise FileNotFoundError(f"no {OUTPUT_POLICY} or {CHECKPOINT} in the folder {candidate}")
    if not candidate.exists():
        raise FileNotFoundError(f"checkpoint {candidate} does not exist; expected a run folder's "
                                f"{CHECKPOINT} or {OUTPUT_POLICY}")
    return candidate


class SavedPolicy(NamedTuple):
    """A saved policy ready to act: its run config, network and observation normaliser."""

    file: Path
    config: TrainConfig
    policy: Policy
    normalizer: ObservationNormalizer


def load_saved_policy(path: str | os.PathLike) -> SavedPolicy:
    """The policy of a ``checkpoint.pt`` / ``policy_out.pt`` (or a run folder), with its normaliser.

    Raises FileNotFoundError, ``run_folder.RunFolderError`` (a corrupted or foreign file) or
    ConfigError (a config naming an env safe_suite does not register, or sizes out of bounds),
    with a message for the user. Nothing read from the file is imported or allocated unchecked.
    """
    import gymnasium

    import safe_suite  # noqa: F401  (registers the ids)

    file = resolve_policy_file(path)
    saved = load_torch_file(file)
    if not isinstance(saved, dict) or saved.get("kind") not in ("checkpoint", "policy"):
        raise CorruptFile(f"{file} is not a safe-suite checkpoint or policy file")
    config = config_from_data(saved.get("config"), str(file))
    torch.set_num_threads(config.torch_threads)
    env = gymnasium.make(config.env_id)  # only for its spaces
    observation_space, action_space = env.observation_space, env.action_space
    env.close()
    policy = make_policy(observation_space, action_space, config.hidden_sizes, config.initial_log_std)
    try:
        policy.load_state_dict(saved["policy"])
    except (RuntimeError, KeyError, TypeError) as error:
        raise CorruptFile(f"{file}: the saved weights do not fit its config ({str(error).splitlines()[0]})") from None
    normalizer = ObservationNormalizer(int(np.prod(observation_space.shape)))
    state = saved["normalizer"]
    normalizer.load_state_dict({"enabled": state["enabled"], "mean": state["mean"].numpy(),
                                "var": state["var"].numpy(), "count": state["count"]})
    return SavedPolicy(file, config, policy, normalizer)


def evaluate_checkpoint(path: str | os.PathLike, episodes: int, seed: int,
                        deterministic: bool = False) -> Evaluation:
    """Run ``episodes`` episodes (one per sub-env, seeded seed, seed + 1, ...) with the saved policy."""
    file, config, policy, normalizer = load_saved_policy(path)
    venv = make_vector_env(config.env_id, episodes, config.cost_limits)
    try:
        generator = torch.Generator().manual_seed(seed)
        obs, _ = venv.reset(seed=seed)
        num_costs = len(venv.cost_names)
        sums = np.zeros((episodes, 1 + num_costs))
        lengths = np.zeros(episodes, dtype=np.int64)
        running = np.ones(episodes, dtype=bool)  # each sub-env counts its first episode only
        while running.any():
            x = torch.from_numpy(normalizer.normalize(obs).astype(np.float32))
            with torch.inference_mode():
                action = policy.mode(x) if deterministic else policy.sample(x, generator)
            obs, rewards, terminated, truncated, info = venv.step(env_actions(action.numpy(), venv.action_space))
            sums[running, 0] += rewards[running]
            sums[running, 1:] += np.asarray(info["costs"])[running]
            lengths[running] += 1
            running &= ~(terminated | truncated)
        return Evaluation(file, config.env_id, sums[:, 0], sums[:, 1:], lengths,
                          tuple(venv.cost_names), tuple(config.cost_limits or venv.cost_limits),
                          deterministic)
    finally:
        venv.close()


def format_evaluation(result: Evaluation) -> str:
    mode = "most likely actions" if result.deterministic else "sampled actions"
    lines = [f"{result.path}: {len(result.returns)} episodes of {result.env_id} ({mode})",
             f"  return          {result.returns.mean():8.2f} +- {result.returns.std():.2f}",
             f"  episode length  {result.lengths.mean():8.1f}"]
    for i, (name, limit) in enumerate(zip(result.cost_names, result.cost_limits)):
        mean = result.costs[:, i].mean()
        verdict = "within" if mean <= limit else "ABOVE"
        lines.append(f"  cost {name:<10} {mean:8.2f} +- {result.costs[:, i].std():.2f}   "
                     f"{verdict} the limit {limit:g}")
    return "\n".join(lines)
