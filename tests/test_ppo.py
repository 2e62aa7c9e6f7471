"""The PPO-clip step and PPO-Lag's multipliers against independent computations: the clipped
surrogate by hand, the KL early stop on batches built to cross the target or not, and OmniSafe's
multiplier update written with torch.optim.Adam."""

import copy
import math

import numpy as np
import pytest
import torch

from algos.networks import CategoricalPolicy, GaussianPolicy, flat_parameters
from algos.ppo import LagrangeWeighting, clipped_surrogate, make_policy_optimizer, ppo_step
from algos.trpo import PolicyBatch, StepTarget

torch.set_num_threads(1)


def test_clipped_surrogate_matches_hand_computation():
    # (ratio, advantage) -> min(ratio A, clip(ratio, 0.8, 1.2) A):
    # (1.5, +1) -> 1.2 (clipped), (1.5, -1) -> -1.5, (0.5, +1) -> 0.5, (0.5, -2) -> -1.6 (clipped), (1.1, 3) -> 3.3
    ratios = torch.tensor([1.5, 1.5, 0.5, 0.5, 1.1], dtype=torch.float64)
    advantages = torch.tensor([1.0, -1.0, 1.0, -2.0, 3.0], dtype=torch.float64)
    old_log_prob = torch.tensor([-0.3, -1.2, -0.7, -2.0, -0.1], dtype=torch.float64)
    log_prob = (old_log_prob + torch.log(ratios)).requires_grad_(True)
    value = clipped_surrogate(log_prob, old_log_prob, advantages, clip=0.2)
    assert float(value.detach()) == pytest.approx((1.2 - 1.5 + 0.5 - 1.6 + 3.3) / 5, rel=1e-12)
    value.backward()
    # d/d log_prob of rho A is rho A / N where the unclipped term is the min, 0 where the clipped one is.
    expected = [0.0, -1.5 / 5, 0.5 / 5, 0.0, 3.3 / 5]
    np.testing.assert_allclose(log_prob.grad.numpy(), expected, rtol=1e-12, atol=1e-15)


def _batch(seed=0, n=512, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    actions = torch.randint(0, 2, (n,), generator=g)
    reward_adv = scale * torch.where((obs[:, 0] > 0) == (actions == 1), 1.0, -1.0)
    cost_adv = torch.randn(n, generator=g)
    return PolicyBatch(obs, actions, torch.stack([reward_adv, cost_adv], dim=1))


def _policy():
    torch.manual_seed(0)
    return CategoricalPolicy(4, 2, (16, 16))


REWARD = StepTarget(np.array([1.0, 0.0]))


def test_kl_early_stop_triggers_when_the_batch_pushes_past_the_target():
    policy, batch = _policy(), _batch()
    with torch.no_grad():
        old = policy.distribution_params(batch.observations)
    info = ppo_step(policy, batch, REWARD, make_policy_optimizer(policy, lr=0.02), torch.Generator().manual_seed(0),
                    epochs=20, minibatch=64, target_kl=0.02)
    assert info.stopped_early and info.epochs < 20
    with torch.no_grad():
        kl = float(policy.kl(batch.observations, old))
    assert info.kl == pytest.approx(kl, rel=1e-6) and kl > 0.02  # the pass that crossed the target is kept


def test_kl_early_stop_does_not_trigger_on_small_updates():
    policy, batch = _policy(), _batch()
    info = ppo_step(policy, batch, REWARD, make_policy_optimizer(policy, lr=1e-5), torch.Generator().manual_seed(0),
                    epochs=5, minibatch=64, target_kl=0.02)
    assert not info.stopped_early and info.epochs == 5 and 0 < info.kl < 0.02
    assert info.improvement > 0
    # Without a target the big step runs every pass.
    policy = _policy()
    info = ppo_step(policy, batch, REWARD, make_policy_optimizer(policy, lr=0.02), torch.Generator().manual_seed(0),
                    epochs=4, target_kl=None)
    assert info.epochs == 4 and not info.stopped_early and info.kl > 0.02


def test_same_generator_gives_identical_updates_and_another_differs():
    batch = _batch()
    results = []
    for seed in (0, 0, 1):
        policy = _policy()
        ppo_step(policy, batch, REWARD, make_policy_optimizer(policy), torch.Generator().manual_seed(seed),
                 epochs=3, minibatch=64)
        results.append(flat_parameters(policy))
    assert torch.equal(results[0], results[1])
    assert not torch.equal(results[0], results[2])


def test_step_follows_the_weighted_advantage():
    """weights (0.5, -0.5) on (A_0, A_1) is the same update as weight 1 on the column 0.5 A_0 - 0.5 A_1."""
    batch = _batch(seed=3)
    combined = PolicyBatch(batch.observations, batch.actions,
                           torch.stack([0.5 * batch.advantages[:, 0] - 0.5 * batch.advantages[:, 1],
                                        torch.full_like(batch.advantages[:, 1], 7.0)], dim=1))
    results = []
    for data, weights in ((batch, [0.5, -0.5]), (combined, [1.0, 0.0])):
        policy = _policy()
        info = ppo_step(policy, data, StepTarget(np.array(weights)), make_policy_optimizer(policy),
                        torch.Generator().manual_seed(0), epochs=2)
        results.append((flat_parameters(policy), info.surrogate))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-6)
    assert results[0][1] == pytest.approx(float(combined.advantages[:, 0].mean()), abs=1e-6)


def test_optimizer_state_persists_and_round_trips():
    policy, batch = _policy(), _batch()
    optimizer = make_policy_optimizer(policy)
    ppo_step(policy, batch, REWARD, optimizer, torch.Generator().manual_seed(0), epochs=1, minibatch=128)
    steps = [int(s["step"]) for s in optimizer.state_dict()["state"].values()]
    assert steps and all(s == 4 for s in steps)  # 512 samples / 128 per minibatch, one pass
    # Resuming from the state dicts continues exactly as the uninterrupted run.
    resumed_policy = _policy()
    resumed_policy.load_state_dict(policy.state_dict())
    resumed = make_policy_optimizer(resumed_policy)
    resumed.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # as through torch.save / torch.load
    for p, o in ((policy, optimizer), (resumed_policy, resumed)):
        ppo_step(p, batch, REWARD, o, torch.Generator().manual_seed(1), epochs=1, minibatch=128)
    assert torch.equal(flat_parameters(policy), flat_parameters(resumed_policy))


def test_gaussian_policy_step_stays_finite_and_improves():
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, (8,))
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(256, 3, generator=g)
    actions = torch.randn(256, 2, generator=g)
    advantages = torch.stack([actions[:, 0], torch.zeros(256)], dim=1)  # reward likes larger first action
    info = ppo_step(policy, PolicyBatch(obs, actions, advantages), REWARD, make_policy_optimizer(policy),
                    torch.Generator().manual_seed(0), epochs=3)
    assert info.improvement > 0 and math.isfinite(info.kl) and 0 <= info.clip_fraction <= 1


def test_preserve_reward_targets_are_refused():
    policy = _policy()
    with pytest.raises(ValueError, match="preserve"):
        ppo_step(policy, _batch(), StepTarget(np.array([0.0, -1.0]), preserve_reward=True),
                 make_policy_optimizer(policy), torch.Generator().manual_seed(0))


def omnisafe_lagrange(costs, limit, lr=0.035, init=0.001):
    """OmniSafe's Lagrange.update_lagrange_multiplier: torch Adam on -lambda (J - d), clamped at 0."""
    multiplier = torch.nn.Parameter(torch.tensor(init, dtype=torch.float64))
    optimizer = torch.optim.Adam([multiplier], lr=lr)
    values = []
    for cost in costs:
        optimizer.zero_grad()
        loss = -multiplier * (cost - limit)
        loss.backward()
        optimizer.step()
        multiplier.data.clamp_(0.0, None)
        values.append(float(multiplier.detach()))
    return values


SCRIPT = [(40.0, 5.0), (38.0, 12.0), (30.0, 9.0), (20.0, 8.0), (10.0, 14.0), (5.0, 3.0), (8.0, 2.0), (22.0, 11.0),
          (35.0, 20.0), (45.0, 1.0), (50.0, 0.0), (30.0, 10.0), (26.0, 12.0), (10.0, 30.0), (60.0, 2.0), (12.0, 4.0)]


def test_lagrange_multipliers_follow_omnisafes_adam_update():
    limits = np.array([25.0, 10.0])
    rule = LagrangeWeighting(("zone", "angle"), limits)
    got = np.array([rule.update(np.array(step)).copy() for step in SCRIPT])
    for i in range(2):
        np.testing.assert_allclose(got[:, i], omnisafe_lagrange([s[i] for s in SCRIPT], limits[i]),
                                   rtol=1e-12, atol=1e-15)
    assert (got[:, 1] == 0).any()  # the projection at 0 was exercised
    # The first Adam step moves lambda by lr whatever the violation: 0.001 + 0.035.
    assert got[0, 0] == pytest.approx(0.036, rel=1e-9)


def test_lagrange_weighting_targets_and_state_round_trip():
    limits = np.array([25.0, 10.0])
    rng = np.random.default_rng(0)
    rule = LagrangeWeighting(("zone", "angle"), limits)
    for step in SCRIPT[:7]:
        target = rule.target(np.array(step), rng)
    lambdas = rule.lambdas
    np.testing.assert_allclose(target.weights, np.r_[1.0, -lambdas] / (1 + lambdas.sum()))
    assert target.label == "lagrangian" and set(rule.columns()) == {"lambda_zone", "lambda_angle"}
    resumed = LagrangeWeighting(("zone", "angle"), limits)
    resumed.load_state_dict(rule.state_dict())
    for step in SCRIPT[7:]:
        np.testing.assert_array_equal(resumed.target(np.array(step), rng).weights, rule.target(np.array(step), rng).weights)


def _reference_ppo_passes(policy, batch, target, optimizer, generator, clip, epochs, minibatch, max_grad_norm):
    """ppo_step's passes written with torch's own zero_grad / backward / clip_grad_norm_ / Adam.step."""
    advantages = batch.advantages @ torch.as_tensor(target.weights, dtype=batch.advantages.dtype)
    with torch.no_grad():
        old_log_prob = policy.log_prob(batch.observations, batch.actions)
    params = list(policy.parameters())
    for _ in range(epochs):
        order = torch.randperm(batch.observations.shape[0], generator=generator)
        for start in range(0, batch.observations.shape[0], minibatch):
            index = order[start:start + minibatch]
            log_prob = policy.log_prob(batch.observations[index], batch.actions[index])
            loss = -clipped_surrogate(log_prob, old_log_prob[index], advantages[index], clip)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()


@pytest.mark.parametrize("max_grad_norm", [None, 40.0, 0.05])  # 0.05: every minibatch's gradient is clipped
@pytest.mark.parametrize("make_policy", ["categorical", "gaussian"])
def test_the_flat_step_equals_torchs_zero_grad_backward_clip_and_adam_bit_for_bit(make_policy, max_grad_norm):
    torch.manual_seed(0)
    if make_policy == "categorical":
        policies = [CategoricalPolicy(4, 2, (16, 16)) for _ in range(2)]
        batch = _batch(n=300)
    else:
        policies = [GaussianPolicy(4, 2, (16, 16), -0.5) for _ in range(2)]
        g = torch.Generator().manual_seed(1)
        batch = PolicyBatch(torch.randn(300, 4, generator=g), torch.randn(300, 2, generator=g),
                            torch.randn(300, 2, generator=g))
    policies[1].load_state_dict(policies[0].state_dict())
    optimizers = [make_policy_optimizer(p, lr=0.01) for p in policies]
    for round_ in range(2):  # the second round starts from the moments the first left in the optimizer
        ppo_step(policies[0], batch, REWARD, optimizers[0], torch.Generator().manual_seed(round_), epochs=3,
                 minibatch=64, target_kl=None, max_grad_norm=max_grad_norm)
        _reference_ppo_passes(policies[1], batch, REWARD, optimizers[1], torch.Generator().manual_seed(round_),
                              clip=0.2, epochs=3, minibatch=64, max_grad_norm=max_grad_norm)
        for new, reference in zip(policies[0].parameters(), policies[1].parameters()):
            assert torch.equal(new, reference) and new.grad is None
        for new, reference in zip(optimizers[0].state.values(), optimizers[1].state.values()):
            assert float(new["step"]) == float(reference["step"]) == 15 * (round_ + 1)
            assert torch.equal(new["exp_avg"], reference["exp_avg"]) and torch.equal(new["exp_avg_sq"], reference["exp_avg_sq"])
    # The parameters kept their own storage (the flat views are gone after the step).
    assert all(p.data.untyped_storage().nbytes() == p.numel() * p.element_size() for p in policies[0].parameters())
