"""How well CPO's linear cost model predicts the cost change of its own step, from a run's checkpoint.

    python docs/scripts/cpo_cost_model.py runs/loco_halfcheetah/SafeHalfCheetahVelocity-v0/cpo/seed_0 --trials 6

Used by docs/locomotion.md ("Why CPO ends above its limit"). For each trial, at the run's last
checkpoint (the state after its last iteration), it collects five kinds of batches with the same
settings as training (steps, sub-envs, the frozen observation normaliser):

- batch A, on which CPO's step is computed exactly as in training (``algos.cpo.cpo_step``: the
  reward advantage standardised, raw cost advantages, B scaled by samples per finished episode);
- two independent batches of the old policy: J_old, and a second estimate of the cost gradient B;
- two batches of the stepped policy: J_new; then the same two seeds again after the observation
  normaliser has taken in batch A (``normalizer.update``), as training does after every step, for
  the stepped and for the old policy.

It prints, per trial, the cost change the step predicts with batch A's gradient (B_A.x, what CPO's
constraint c + B x <= 0 uses), with the independent gradient (B_B.x), and the realised changes.
Every batch is seeded, so the numbers repeat exactly.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
import torch

from algos.core import PolicyBatch, standardize
from algos.cpo import cpo_step
from algos.networks import ObservationNormalizer, Policy
from algos.rollout import Rollout, collect_rollout
from algos.run_folder import RunFolder, read_config
from algos.train import advantages_and_targets, build_state, iteration_randomness, make_vector_env, restore_state
from algos.trust_region import flat_grad


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished CPO run folder (config.json, checkpoint.pt)")
    parser.add_argument("--trials", type=int, default=5, help="batches A to step from (default 5)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    config = read_config(args.run)
    if config.algo != "cpo":
        raise SystemExit(f"{args.run}: algo is {config.algo!r}; this probe needs a cpo run")
    if config.cpo_cost_units != "episode":  # the batch below is prepared as training does for these units
        raise SystemExit(f"{args.run}: cpo_cost_units is {config.cpo_cost_units!r}; this probe reproduces 'episode' only")
    venv = make_vector_env(config.env_id, config.num_envs, config.cost_limits, threads=1)
    state = build_state(config, venv)
    restore_state(state, RunFolder(args.run).load_checkpoint())
    limits = np.asarray(config.cost_limits, dtype=np.float64)
    steps_per_env = config.steps_per_iteration // config.num_envs

    def collect(policy: Policy, k: int, normalizer: ObservationNormalizer | None = None) -> Rollout:
        _, generator, _ = iteration_randomness(config.seed + 1000, k)
        return collect_rollout(venv, policy, normalizer or state.normalizer, steps_per_env, 7919 * k + 13, generator)

    def prepared(rollout: Rollout) -> tuple[PolicyBatch, np.ndarray, float]:
        advantages, _ = advantages_and_targets(config, state.critics, state.normalizer, rollout)
        flat = standardize(advantages.reshape(-1, advantages.shape[-1]), slice(0, 1))
        obs = torch.from_numpy(rollout.observations.reshape(-1, rollout.observations.shape[-1]))
        actions = torch.from_numpy(rollout.actions.reshape(obs.shape[0], *rollout.actions.shape[2:]))
        scale = obs.shape[0] / max(len(rollout.episodes.returns), 1)
        return PolicyBatch(obs, actions, torch.from_numpy(flat.astype(np.float32))), rollout.episodes.costs.mean(0), scale

    def cost_gradient(batch: PolicyBatch, scale: float) -> np.ndarray:
        log_prob = state.policy.log_prob_of(state.policy.distribution_params(batch.observations), batch.actions)
        surrogate = (torch.exp(log_prob - log_prob.detach()) * batch.advantages[:, 1]).mean()
        return scale * flat_grad(surrogate, list(state.policy.parameters())).double().numpy()

    def mean_cost(rollouts: list[Rollout]) -> float:
        return float(np.mean([r.episodes.costs.mean(0)[0] for r in rollouts]))

    results = []
    for trial in range(args.trials):
        base = 10 * trial
        rollout_a = collect(state.policy, base)
        batch_a, cost_a, scale_a = prepared(rollout_a)
        old = [collect(state.policy, base + 1 + i) for i in range(2)]
        batch_b, _, scale_b = prepared(old[0])
        gradient_a, gradient_b = cost_gradient(batch_a, scale_a), cost_gradient(batch_b, scale_b)
        stepped = copy.deepcopy(state.policy)
        info = cpo_step(stepped, batch_a, cost_a - limits, config.max_kl, config.cg_iterations, config.cg_damping,
                        config.line_search_steps, config.line_search_backtrack, config.fvp_subsample, scale_a)
        step = info.solution.step * info.step_fraction
        updated = copy.deepcopy(state.normalizer)
        updated.update(rollout_a.raw_observations)
        j_old = mean_cost(old)
        row = (float(gradient_a @ step), float(gradient_b @ step),
               mean_cost([collect(stepped, base + 5 + i) for i in range(2)]) - j_old,
               mean_cost([collect(stepped, base + 5 + i, updated) for i in range(2)]) - j_old,
               mean_cost([collect(state.policy, base + 1 + i, updated) for i in range(2)]) - j_old)
        results.append(row)
        cosine = float(gradient_a @ gradient_b / np.linalg.norm(gradient_a) / np.linalg.norm(gradient_b))
        print(f"trial {trial}: J_A {cost_a[0]:.1f}, J_old {j_old:.1f}, {info.solution.case}, fraction "
              f"{info.step_fraction:.2f} | predicted dJ: B_A.x {row[0]:+.1f}, B_B.x {row[1]:+.1f} | realised dJ "
              f"{row[2]:+.1f}; after the normaliser update {row[3]:+.1f} (old policy {row[4]:+.1f}) | "
              f"cos(B_A, B_B) {cosine:.2f}", flush=True)
    table = np.array(results)
    mean, sem = table.mean(0), table.std(0) / np.sqrt(len(table))
    print(f"mean over {len(table)} trials (± standard error): predicted B_A.x {mean[0]:+.2f}, B_B.x {mean[1]:+.2f}; "
          f"realised {mean[2]:+.2f} ± {sem[2]:.2f}; after the normaliser update {mean[3]:+.2f} ± {sem[3]:.2f} "
          f"(old policy {mean[4]:+.2f} ± {sem[4]:.2f})")


if __name__ == "__main__":
    main()
