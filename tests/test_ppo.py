"""The PPO-clip step and PPO-Lag's multipliers against independent computations: the clipped
surrogate by hand, the hand-written minibatch gradient (``SurrogateGradient``) against autograd, the
KL early stop on batches built to cross the target or not, and OmniSafe's multiplier update written
with torch.optim.Adam.

``autograd_ppo_step`` below is ``ppo_step`` as it was before ``SurrogateGradient`` (autograd's
backward into flat gradient views, then ``FlatAdam``), kept as a second reference and for the
side-by-side timing quoted in ``algos.ppo.ppo_step``::

    python tests/test_ppo.py [rounds]
"""

import copy
import math
import statistics
import sys
import time
from typing import Sequence

import numpy as np
import pytest
import torch

from algos.core import PolicyBatch, StepTarget
from algos.fast.adam import FlatAdam, flat_adam_from, write_adam_state
from algos.fast.ppo_gradient import SurrogateGradient
from algos.lagrange import LagrangeWeighting
from algos.networks import CategoricalPolicy, GaussianPolicy, flat_parameters
from algos.ppo import PPOInfo, clipped_surrogate, make_policy_optimizer, ppo_step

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
    """A variant's request (CRPO's projected rectification, a property of the natural direction) is refused."""
    from algos.variants.crpo_projected import Protection

    policy = _policy()
    with pytest.raises(ValueError, match="request"):
        ppo_step(policy, _batch(), StepTarget(np.array([0.0, -1.0]), request=Protection(preserve_reward=True)),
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
def test_ppo_step_equals_torchs_zero_grad_backward_clip_and_adam_to_float32_rounding(make_policy, max_grad_norm):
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
            torch.testing.assert_close(new, reference, rtol=0, atol=1e-5)
            assert new.grad is None
        for new, reference in zip(optimizers[0].state.values(), optimizers[1].state.values()):
            assert float(new["step"]) == float(reference["step"]) == 15 * (round_ + 1)
            assert new["step"].dtype == reference["step"].dtype
            torch.testing.assert_close(new["exp_avg"], reference["exp_avg"], rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(new["exp_avg_sq"], reference["exp_avg_sq"], rtol=1e-4, atol=1e-9)
    # The parameters kept their own storage.
    assert all(p.data.untyped_storage().nbytes() == p.numel() * p.element_size() for p in policies[0].parameters())


# --- the hand-written gradient ------------------------------------------------------------------------------

SHAPES = [  # (policy, obs_dim, actions, hidden): the suite's CartPole / Acrobot / velocity shapes, and small ones
    ("categorical", 4, 2, (128, 128)), ("categorical", 6, 3, (128, 128)), ("gaussian", 11, 1, (64, 64)),
    ("gaussian", 11, 3, (64, 64)), ("categorical", 5, 3, (7,)), ("gaussian", 5, 2, ()), ("gaussian", 3, 2, (6, 5, 4)),
]


def _policy_of(kind, obs_dim, num_actions, hidden, seed=0, dtype=torch.float32):
    """A policy moved away from its initialisation (whose output layer is near zero), so ratios spread."""
    torch.manual_seed(seed)
    policy = (CategoricalPolicy if kind == "categorical" else GaussianPolicy)(obs_dim, num_actions, hidden).to(dtype)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return policy


def _surrogate_batch(policy, obs_dim, num_actions, num_samples, tie, seed=0):
    """Observations, actions, old log-probs and advantages with every case of the clipped surrogate's
    gradient: the samples at shuffled positions ``tie`` have rho = 1 exactly (the first minibatch
    of every ppo_step), the others ratios spread over [0.5, 1.7] (outside [0.8, 1.2] on both sides)
    with advantages of both signs, and some advantages exactly 0."""
    dtype = next(policy.parameters()).dtype
    g = torch.Generator().manual_seed(seed)
    observations = torch.randn(num_samples, obs_dim, generator=g, dtype=dtype)
    if policy.discrete:
        actions = torch.randint(0, num_actions, (num_samples,), generator=g)
    else:
        actions = torch.randn(num_samples, num_actions, generator=g, dtype=dtype)
    with torch.no_grad():
        log_prob = policy.log_prob(observations, actions)
    ratios = 0.5 + 1.2 * torch.rand(num_samples, generator=g, dtype=dtype)
    old_log_prob = log_prob - torch.log(ratios)
    with torch.no_grad():  # rho = 1 exactly on the tie rows, as the minibatch of exactly those rows computes it
        old_log_prob[tie] = policy.log_prob(observations[tie], actions[tie])  # (a whole-batch forward may round otherwise)
    advantages = torch.randn(num_samples, generator=g, dtype=dtype)
    advantages[::17] = 0.0
    return observations, actions, old_log_prob, advantages


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind,obs_dim,num_actions,hidden", SHAPES)
def test_minibatch_gradient_equals_autograd(kind, obs_dim, num_actions, hidden, dtype):
    """float64: the formula (1e-10 of each tensor's largest entry); float32: to rounding (3e-5 of it:
    autograd's own float32 gradient is 1e-6 to 1.6e-5 away from the float64 one at these shapes)."""
    policy = _policy_of(kind, obs_dim, num_actions, hidden, dtype=dtype)
    num_samples = 200
    order = torch.randperm(num_samples, generator=torch.Generator().manual_seed(3))
    observations, actions, old_log_prob, advantages = _surrogate_batch(policy, obs_dim, num_actions, num_samples,
                                                                       tie=order[:64])
    surrogate = SurrogateGradient(policy, observations, actions, old_log_prob, advantages, clip=0.2)
    surrogate.shuffle(order)
    tolerance = 1e-10 if dtype == torch.float64 else 3e-5
    cases = set()
    for start, stop in [(0, 64), (64, 128), (128, 200), (0, 200), (64, 128)]:  # full, short and repeated minibatches
        index = order[start:stop]
        with torch.no_grad():
            ratio = torch.exp(policy.log_prob(observations[index], actions[index]) - old_log_prob[index])
        cases |= set(zip(((ratio > 1.2).int() - (ratio < 0.8).int()).tolist(), torch.sign(advantages[index]).tolist()))
        if start == 0:
            assert torch.equal(ratio[:64], torch.ones(64, dtype=dtype))  # the tie of torch.min at rho = 1
        loss = -clipped_surrogate(policy.log_prob(observations[index], actions[index]), old_log_prob[index],
                                  advantages[index], 0.2)
        expected = torch.autograd.grad(loss, list(policy.parameters()))
        surrogate.minibatch_gradient(start, stop)
        for got, want in zip(surrogate.unflatten(surrogate.gradient), expected, strict=True):
            assert got.shape == want.shape
            torch.testing.assert_close(got, want, rtol=0, atol=tolerance * float(want.abs().max()))
    # Clipped below and above with either sign of A (the gradient 0 or rho A), inside, and A = 0.
    assert {(-1, 1.0), (-1, -1.0), (1, 1.0), (1, -1.0), (0, 1.0), (0, -1.0), (0, 0.0)} <= cases


@pytest.mark.parametrize("kind", ["categorical", "gaussian"])
def test_flatten_and_unflatten_are_inverse_and_follow_the_module_order(kind):
    policy = _policy_of(kind, 3, 2, (4, 5), dtype=torch.float64)
    observations, actions, old_log_prob, advantages = _surrogate_batch(policy, 3, 2, 10, tie=slice(0, 0))
    surrogate = SurrogateGradient(policy, observations, actions, old_log_prob, advantages, clip=0.2)
    parameters = [p.detach().clone() for p in policy.parameters()]
    assert torch.equal(surrogate.parameters, surrogate.flatten(parameters))
    for got, want in zip(surrogate.unflatten(surrogate.parameters), parameters, strict=True):
        assert torch.equal(got, want) and got.is_contiguous()
    surrogate.parameters.add_(1.0)
    surrogate.write_parameters()
    for p, want in zip(policy.parameters(), parameters):
        assert torch.equal(p.detach(), want + 1.0)


def test_surrogate_gradient_refuses_a_policy_it_does_not_implement():
    policy = CategoricalPolicy(3, 2, (4,))
    policy.logits_net[1] = torch.nn.ReLU()
    with pytest.raises(ValueError, match="SurrogateGradient"):
        SurrogateGradient(policy, torch.zeros(4, 3), torch.zeros(4, dtype=torch.long), torch.zeros(4), torch.zeros(4), 0.2)


# --- the step as it was before SurrogateGradient: autograd, flat gradient views, FlatAdam ---------------------

class FlatParameters:
    """A module's parameters and gradients as views of two flat tensors, for the length of a ``with``
    (the old ``algos.ppo.FlatParameters``): autograd accumulates into the flat ``.grad`` views."""

    def __init__(self, parameters: Sequence[torch.nn.Parameter]):
        self.module_parameters = list(parameters)
        self.shapes = [p.shape for p in self.module_parameters]
        self.sizes = [p.numel() for p in self.module_parameters]
        self.parameters = torch.cat([p.detach().reshape(-1) for p in self.module_parameters])
        self.gradient = torch.zeros_like(self.parameters)
        self._storage: list[torch.Tensor] = []

    def views(self, flat):
        return [chunk.view(shape) for chunk, shape in zip(torch.split(flat, self.sizes), self.shapes)]

    def flatten(self, tensors):
        return torch.cat([t.reshape(-1) for t in tensors])

    def unflatten(self, flat):
        return [view.clone() for view in self.views(flat)]

    def __enter__(self):
        self._storage = [p.data for p in self.module_parameters]
        for parameter, value, gradient in zip(self.module_parameters, self.views(self.parameters),
                                              self.views(self.gradient)):
            parameter.data = value
            parameter.grad = gradient
        return self

    def __exit__(self, *exc_info):
        for parameter, storage in zip(self.module_parameters, self._storage):
            storage.copy_(parameter.data)
            parameter.data = storage
            parameter.grad = None
        self._storage = []

    def clip_gradient_norm(self, max_norm):
        norms = torch._foreach_norm(self.views(self.gradient), 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        self.gradient.mul_(torch.clamp(max_norm / (total + 1e-6), max=1.0))


def autograd_ppo_step(policy, batch, target, optimizer, generator, clip=0.2, epochs=40, minibatch=64,
                      target_kl=0.02, max_grad_norm=40.0):
    """``algos.ppo.ppo_step`` before ``SurrogateGradient``: the same passes, the gradient by autograd."""
    obs, actions = batch.observations, batch.actions
    advantages = batch.advantages @ torch.as_tensor(target.weights, dtype=batch.advantages.dtype)
    with torch.no_grad():
        old_params = policy.distribution_params(obs)
        old_log_prob = policy.log_prob_of(old_params, actions)
    surrogate_before = float(advantages.mean())
    params = list(policy.parameters())
    num_samples = obs.shape[0]
    epochs_run, kl, stopped_early = 0, 0.0, False
    with FlatParameters(params) as flat:
        adam: FlatAdam = flat_adam_from(optimizer, params, flat, "ppo_step")
        for _ in range(epochs):
            order = torch.randperm(num_samples, generator=generator)
            for start in range(0, num_samples, minibatch):
                index = order[start:start + minibatch]
                log_prob = policy.log_prob(obs[index], actions[index])
                loss = -clipped_surrogate(log_prob, old_log_prob[index], advantages[index], clip)
                flat.gradient.zero_()
                loss.backward()
                if max_grad_norm is not None:
                    flat.clip_gradient_norm(max_grad_norm)
                with torch.no_grad():
                    adam.step()
            epochs_run += 1
            with torch.no_grad():
                kl = float(policy.kl(obs, old_params))
            if target_kl is not None and kl > target_kl:
                stopped_early = True
                break
        write_adam_state(optimizer, params, flat, adam)
    with torch.no_grad():
        log_prob = policy.log_prob(obs, actions)
        surrogate_after = float(clipped_surrogate(log_prob, old_log_prob, advantages, clip))
        ratio = torch.exp(log_prob - old_log_prob)
        clip_fraction = float(((ratio - 1.0).abs() > clip).double().mean())
    return PPOInfo(surrogate_before, surrogate_after - surrogate_before, kl, epochs_run, stopped_early, clip_fraction)


def _velocity_batch(num_samples, obs_dim, action_dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    return PolicyBatch(torch.randn(num_samples, obs_dim, generator=g), 0.6 * torch.randn(num_samples, action_dim, generator=g),
                       torch.randn(num_samples, 2, generator=g))


def _cartpole_batch(num_samples, obs_dim, num_actions, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(num_samples, obs_dim, generator=g)
    actions = torch.randint(0, num_actions, (num_samples,), generator=g)
    reward = torch.where((obs[:, 0] > 0) == (actions == 1), 1.0, -1.0) + 0.3 * torch.randn(num_samples, generator=g)
    return PolicyBatch(obs, actions, torch.stack([reward, torch.randn(num_samples, generator=g)], dim=1))


@pytest.mark.parametrize("kind,target_kl", [("categorical", 0.02), ("gaussian", 0.005)])
def test_ppo_step_equals_the_autograd_step_with_the_kl_stop(kind, target_kl):
    """40 passes, clipping at 40, a KL stop, on a suite-shaped batch and a freshly initialised policy:
    the same passes (the KL stop at the same one), parameters and info to float32 rounding."""
    torch.manual_seed(0)
    if kind == "categorical":
        base, batch = CategoricalPolicy(4, 2, (128, 128)), _cartpole_batch(1000, 4, 2)
    else:
        base, batch = GaussianPolicy(11, 3, (64, 64)), _velocity_batch(1000, 11, 3)
    results = []
    for step in (autograd_ppo_step, ppo_step):
        policy = copy.deepcopy(base)
        optimizer = make_policy_optimizer(policy)
        info = step(policy, batch, REWARD, optimizer, torch.Generator().manual_seed(0), target_kl=target_kl)
        results.append((flat_parameters(policy), info, optimizer))
    (reference, reference_info, _), (new, info, _) = results
    assert info.epochs == reference_info.epochs and info.stopped_early == reference_info.stopped_early
    assert 1 < info.epochs < 40 and info.stopped_early  # the stop was exercised
    assert (new - reference).abs().max() < 1e-5
    for a, b in zip(info, reference_info):
        assert a == pytest.approx(b, rel=1e-4, abs=1e-6)


# --- timing (python tests/test_ppo.py) ------------------------------------------------------------------------

def _fresh_policy(kind, obs_dim, num_actions, hidden):
    torch.manual_seed(0)
    return (CategoricalPolicy if kind == "categorical" else GaussianPolicy)(obs_dim, num_actions, hidden)


TIMED = {  # name: batch, policy (freshly initialised); 3 passes of minibatch 64, no KL stop, clipping at 40
    "CartPole (obs 4, 2 actions, (128, 128), 4,000 samples)": (lambda: _cartpole_batch(4000, 4, 2),
                                                               lambda: _fresh_policy("categorical", 4, 2, (128, 128))),
    "Acrobot (obs 6, 3 actions, (128, 128), 4,000 samples)": (lambda: _cartpole_batch(4000, 6, 3),
                                                              lambda: _fresh_policy("categorical", 6, 3, (128, 128))),
    "Hopper (obs 11, action 3, (64, 64), 20,000 samples)": (lambda: _velocity_batch(20_000, 11, 3),
                                                            lambda: _fresh_policy("gaussian", 11, 3, (64, 64))),
}


def time_steps(rounds: int = 5, epochs: int = 3) -> None:
    """Seconds per ppo_step of the autograd step and the new one, alternating, median of ``rounds``,
    one thread: wall time (``perf_counter``) and this thread's CPU time (``thread_time``, which
    leaves out the time other processes on a shared machine take the core)."""
    for name, (make_batch, make_policy) in TIMED.items():
        batch, base = make_batch(), make_policy()
        steps = epochs * math.ceil(batch.observations.shape[0] / 64)
        wall: dict = {autograd_ppo_step: [], ppo_step: []}
        cpu: dict = {autograd_ppo_step: [], ppo_step: []}
        finals = {}
        for _ in range(rounds):
            for step in wall:
                policy = copy.deepcopy(base)
                optimizer = make_policy_optimizer(policy)
                start, start_cpu = time.perf_counter(), time.thread_time()
                step(policy, batch, REWARD, optimizer, torch.Generator().manual_seed(0), epochs=epochs, target_kl=None)
                wall[step].append(time.perf_counter() - start)
                cpu[step].append(time.thread_time() - start_cpu)
                finals[step] = flat_parameters(policy)
        old, new = (statistics.median(s) for s in wall.values())
        old_cpu, new_cpu = (statistics.median(s) for s in cpu.values())
        difference = float((finals[autograd_ppo_step] - finals[ppo_step]).abs().max())
        print(f"{name}: wall autograd {old:.3f} s, ppo_step {new:.3f} s, {old / new:.1f}x "
              f"({1e3 * old / steps:.3f} -> {1e3 * new / steps:.3f} ms a minibatch step); "
              f"CPU {old_cpu:.3f} s vs {new_cpu:.3f} s, {old_cpu / new_cpu:.1f}x; "
              f"max parameter difference after {epochs} passes {difference:.1e}")


if __name__ == "__main__":
    time_steps(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
