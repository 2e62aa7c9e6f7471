"""The hand-written critic fit against autograd and torch.optim.Adam.

``reference_fit_critics`` below is the fit as it was before ``EnsembleRegression`` and ``FlatAdam``
(autograd through ``CriticEnsemble.forward`` and ``torch.optim.Adam.step``), kept here as the
independent computation. Run this file as a script for the side-by-side timing quoted in
``algos.fast.critic_fit.fit_critics``::

    python tests/test_networks_fit.py [rounds]
"""

import copy
import io
import statistics
import sys
import time

import pytest
import torch

from algos.fast.adam import FlatAdam
from algos.fast.critic_fit import EnsembleRegression, fit_critics
from algos.networks import CriticEnsemble

torch.set_num_threads(1)


def reference_fit_critics(critics, optimizer, observations, targets, epochs, minibatch, generator):
    """The autograd fit: minibatches of one randperm an epoch, loss = sum over critics of their MSE."""
    num_samples = observations.shape[0]
    with torch.no_grad():
        loss_before = float((critics(observations) - targets).pow(2).mean(0).sum())
    for _ in range(epochs):
        order = torch.randperm(num_samples, generator=generator)
        for start in range(0, num_samples, minibatch):
            index = order[start:start + minibatch]
            loss = (critics(observations[index]) - targets[index]).pow(2).mean(0).sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return loss_before


def _ensemble(obs_dim, num_critics, hidden_sizes, seed, dtype=torch.float32):
    """A CriticEnsemble moved away from its initialisation (whose output layer is zero)."""
    torch.manual_seed(seed)
    critics = CriticEnsemble(obs_dim, num_critics, hidden_sizes).to(dtype)
    with torch.no_grad():
        for p in critics.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return critics


def _batch(num_samples, obs_dim, num_critics, seed, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    observations = torch.randn(num_samples, obs_dim, generator=g, dtype=dtype)
    targets = torch.randn(num_samples, num_critics, generator=g, dtype=dtype) + observations[:, :1]
    return observations, targets


@pytest.mark.parametrize("num_critics", [1, 2, 3])
@pytest.mark.parametrize("hidden_sizes", [(7,), (6, 5), ()])
def test_hand_written_gradient_equals_autograd_float64(num_critics, hidden_sizes):
    obs_dim, num_samples = 4, 23
    critics = _ensemble(obs_dim, num_critics, hidden_sizes, seed=num_critics, dtype=torch.float64)
    observations, targets = _batch(num_samples, obs_dim, num_critics, seed=10 + num_critics, dtype=torch.float64)
    order = torch.randperm(num_samples, generator=torch.Generator().manual_seed(3))
    regression = EnsembleRegression(critics, observations, targets)
    regression.shuffle(order)
    for start, stop in [(0, 8), (8, 16), (16, 23), (0, 23), (8, 16)]:  # full, short and repeated minibatches
        index = order[start:stop]
        loss = (critics(observations[index]) - targets[index]).pow(2).mean(0).sum()
        expected = torch.autograd.grad(loss, list(critics.parameters()))
        regression.minibatch_gradient(start, stop)
        for got, want in zip(regression.unflatten(regression.gradient), expected):
            assert got.shape == want.shape
            torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


def test_flatten_and_unflatten_are_inverse_and_copy_the_parameters():
    critics = _ensemble(3, 2, (4, 5), seed=0, dtype=torch.float64)
    regression = EnsembleRegression(critics, *_batch(6, 3, 2, seed=0, dtype=torch.float64))
    parameters = [p.detach().clone() for p in critics.parameters()]
    assert torch.equal(regression.parameters, regression.flatten(parameters))
    for got, want in zip(regression.unflatten(regression.parameters), parameters):
        assert torch.equal(got, want)
    regression.parameters.add_(1.0)
    regression.write_parameters()
    for p, want in zip(critics.parameters(), parameters):
        assert torch.equal(p.detach(), want + 1.0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_flat_adam_equals_torch_adam_over_several_steps(dtype):
    g = torch.Generator().manual_seed(0)
    start = torch.randn(300, generator=g, dtype=dtype)
    parameter = torch.nn.Parameter(start.clone())
    torch_adam = torch.optim.Adam([parameter], lr=3e-3, betas=(0.8, 0.99), eps=1e-6)
    flat, gradient = start.clone(), torch.empty_like(start)
    flat_adam = FlatAdam(flat, gradient, torch.zeros_like(start), torch.zeros_like(start), 0, 3e-3, (0.8, 0.99), 1e-6)
    for _ in range(12):
        grad = torch.randn(300, generator=g, dtype=dtype) * torch.rand(300, generator=g, dtype=dtype)
        parameter.grad = grad.clone()
        torch_adam.step()
        gradient.copy_(grad)
        flat_adam.step()
        state = torch_adam.state[parameter]
        if dtype == torch.float64:
            torch.testing.assert_close(flat, parameter.detach(), rtol=0, atol=1e-12)
            torch.testing.assert_close(flat_adam.exp_avg, state["exp_avg"], rtol=0, atol=1e-12)
            torch.testing.assert_close(flat_adam.exp_avg_sq, state["exp_avg_sq"], rtol=0, atol=1e-12)
        else:  # the same ops in the same order as torch's single-tensor Adam: the same float32 numbers
            assert torch.equal(flat, parameter.detach())
            assert torch.equal(flat_adam.exp_avg, state["exp_avg"])
        assert flat_adam.step_count == float(state["step"])


# SafeHopperVelocity-v0's shape (obs 11, reward + 1 cost, (64, 64), minibatch 128) on fewer samples;
# 1,000 samples leave a short last minibatch of 104.
HOPPER_LIKE = dict(obs_dim=11, num_critics=2, hidden_sizes=(64, 64), num_samples=1000, epochs=3, minibatch=128)


def _fit_pair(obs_dim, num_critics, hidden_sizes, num_samples, epochs, minibatch, fits=2, lr=1e-3):
    """The reference and the new fit from the same weights and generators, ``fits`` iterations each."""
    base = _ensemble(obs_dim, num_critics, hidden_sizes, seed=1)
    results = []
    for fit in (reference_fit_critics, fit_critics):
        critics = copy.deepcopy(base)
        optimizer = torch.optim.Adam(critics.parameters(), lr=lr)
        losses, generators = [], []
        for iteration in range(fits):
            observations, targets = _batch(num_samples, obs_dim, num_critics, seed=100 + iteration)
            generator = torch.Generator().manual_seed(7 + iteration)
            losses.append(fit(critics, optimizer, observations, targets, epochs, minibatch, generator))
            generators.append(generator.get_state())
        results.append((critics, optimizer, losses, generators))
    return results


def test_fit_critics_matches_the_autograd_fit_within_1e_5():
    (ref, ref_opt, ref_losses, ref_gens), (new, new_opt, new_losses, new_gens) = _fit_pair(**HOPPER_LIKE)
    for a, b in zip(ref.parameters(), new.parameters()):
        assert (a - b).abs().max() < 1e-5
    assert ref_losses[0] == new_losses[0]  # same weights before the first fit
    assert abs(ref_losses[1] - new_losses[1]) < 1e-5 * max(1.0, abs(ref_losses[1]))
    for a, b in zip(ref_gens, new_gens):  # the same draws from the generator (one randperm an epoch)
        assert torch.equal(a, b)
    ref_state, new_state = ref_opt.state_dict(), new_opt.state_dict()
    assert ref_state["param_groups"] == new_state["param_groups"]
    for index, state in ref_state["state"].items():
        assert set(new_state["state"][index]) == set(state)
        assert new_state["state"][index]["step"].dtype == state["step"].dtype
        assert float(new_state["state"][index]["step"]) == float(state["step"]) == 2 * 3 * 8
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(new_state["state"][index][key], state[key], rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("hidden_sizes", [(16,), (8, 8, 8)])
@pytest.mark.parametrize("num_critics", [1, 3])
@pytest.mark.parametrize("minibatch", [64, 512])  # 300 samples: a short last minibatch of 44; one short minibatch
def test_fit_critics_matches_the_autograd_fit_for_other_shapes(num_critics, hidden_sizes, minibatch):
    (ref, ref_opt, *_), (new, new_opt, *_) = _fit_pair(5, num_critics, hidden_sizes, num_samples=300, epochs=2,
                                                       minibatch=minibatch)
    for a, b in zip(ref.parameters(), new.parameters()):
        assert (a - b).abs().max() < 1e-5
    assert [float(s["step"]) for s in ref_opt.state.values()] == [float(s["step"]) for s in new_opt.state.values()]


def test_fit_critics_without_epochs_changes_nothing():
    critics = _ensemble(3, 2, (4,), seed=0)
    before = [p.detach().clone() for p in critics.parameters()]
    optimizer = torch.optim.Adam(critics.parameters())
    observations, targets = _batch(10, 3, 2, seed=0)
    loss = fit_critics(critics, optimizer, observations, targets, 0, 4, torch.Generator())
    with torch.no_grad():
        assert loss == float((critics(observations) - targets).pow(2).mean(0).sum())
    assert all(torch.equal(a, b) for a, b in zip(critics.parameters(), before))
    assert not optimizer.state


def test_fit_critics_continues_the_state_torch_adam_left_and_leaves_one_torch_adam_continues():
    """Alternating the two fits on one optimizer equals the reference alone: the state is torch's."""
    base = _ensemble(4, 3, (32, 32), seed=2)
    runs = {}
    for name, fits in {"reference": [reference_fit_critics] * 4,
                       "alternating": [fit_critics, reference_fit_critics, fit_critics, reference_fit_critics]}.items():
        critics = copy.deepcopy(base)
        optimizer = torch.optim.Adam(critics.parameters(), lr=3e-3)
        for iteration, fit in enumerate(fits):
            observations, targets = _batch(400, 4, 3, seed=iteration)
            fit(critics, optimizer, observations, targets, 2, 128, torch.Generator().manual_seed(iteration))
        runs[name] = critics
    for a, b in zip(runs["reference"].parameters(), runs["alternating"].parameters()):
        assert (a - b).abs().max() < 1e-5


def test_checkpoint_between_fits_resumes_identically():
    """A checkpoint (torch.save, torch.load(weights_only=True)) between two fits gives the uninterrupted run's numbers."""
    shape = dict(obs_dim=6, num_critics=3, hidden_sizes=(32, 32))
    batches = [_batch(500, 6, 3, seed=s) for s in range(3)]

    def run(critics, optimizer, iterations):
        for i in iterations:
            fit_critics(critics, optimizer, *batches[i], 2, 128, torch.Generator().manual_seed(i))

    base = _ensemble(**shape, seed=3)
    uninterrupted = copy.deepcopy(base)
    optimizer = torch.optim.Adam(uninterrupted.parameters(), lr=3e-3)
    run(uninterrupted, optimizer, range(3))

    first = copy.deepcopy(base)
    first_optimizer = torch.optim.Adam(first.parameters(), lr=3e-3)
    run(first, first_optimizer, range(1))
    buffer = io.BytesIO()
    torch.save({"critics": first.state_dict(), "critic_optimizer": first_optimizer.state_dict()}, buffer)
    buffer.seek(0)
    checkpoint = torch.load(buffer, weights_only=True)
    resumed = _ensemble(**shape, seed=99)  # other weights, overwritten by the checkpoint
    resumed_optimizer = torch.optim.Adam(resumed.parameters(), lr=3e-3)
    resumed.load_state_dict(checkpoint["critics"])
    resumed_optimizer.load_state_dict(checkpoint["critic_optimizer"])
    run(resumed, resumed_optimizer, range(1, 3))

    for a, b in zip(uninterrupted.parameters(), resumed.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(optimizer.state.values(), resumed_optimizer.state.values()):
        assert all(torch.equal(a[key], b[key]) for key in ("step", "exp_avg", "exp_avg_sq"))


def test_fit_critics_refuses_an_optimizer_it_does_not_implement():
    critics = _ensemble(3, 2, (4,), seed=0)
    observations, targets = _batch(10, 3, 2, seed=0)
    for optimizer in (torch.optim.SGD(critics.parameters(), lr=0.1),
                      torch.optim.Adam(critics.parameters(), weight_decay=0.01),
                      torch.optim.Adam(critics.parameters(), amsgrad=True),
                      torch.optim.Adam(list(critics.parameters())[:2])):
        with pytest.raises(ValueError, match="fit_critics"):
            fit_critics(critics, optimizer, observations, targets, 1, 4, torch.Generator())


# --- timing (python tests/test_networks_fit.py) ------------------------------------------------------------

SIZES = {  # name: obs_dim, critics, hidden, samples, epochs, minibatch, critic lr (algos/config.py's defaults)
    "SafeHopperVelocity-v0": (11, 2, (64, 64), 20_000, 10, 128, 1e-3),
    "CartPole": (4, 3, (128, 128), 4_000, 5, 512, 3e-3),
    "Acrobot": (6, 3, (128, 128), 4_000, 5, 512, 3e-3),
}


def time_fits(rounds: int = 5) -> None:
    """Seconds per fit of the reference and the new fit, alternating, median of ``rounds``, one thread.

    Wall time (``perf_counter``) and this thread's CPU time (``thread_time``, which leaves out the
    time other processes on a shared machine take the core).
    """
    for name, (obs_dim, num_critics, hidden, num_samples, epochs, minibatch, lr) in SIZES.items():
        base = _ensemble(obs_dim, num_critics, hidden, seed=0)
        observations, targets = _batch(num_samples, obs_dim, num_critics, seed=0)
        wall: dict = {reference_fit_critics: [], fit_critics: []}
        cpu: dict = {reference_fit_critics: [], fit_critics: []}
        finals = {}
        for _ in range(rounds):
            for fit in wall:
                critics = copy.deepcopy(base)
                optimizer = torch.optim.Adam(critics.parameters(), lr=lr)
                start, start_cpu = time.perf_counter(), time.thread_time()
                fit(critics, optimizer, observations, targets, epochs, minibatch, torch.Generator().manual_seed(0))
                wall[fit].append(time.perf_counter() - start)
                cpu[fit].append(time.thread_time() - start_cpu)
                finals[fit] = torch.cat([p.detach().reshape(-1) for p in critics.parameters()])
        old, new = (statistics.median(s) for s in wall.values())
        old_cpu, new_cpu = (statistics.median(s) for s in cpu.values())
        difference = float((finals[reference_fit_critics] - finals[fit_critics]).abs().max())
        print(f"{name}: wall reference {old:.3f} s, fit_critics {new:.3f} s, {old / new:.1f}x; "
              f"CPU {old_cpu:.3f} s vs {new_cpu:.3f} s, {old_cpu / new_cpu:.1f}x; "
              f"max parameter difference after one fit {difference:.1e}")


if __name__ == "__main__":
    time_fits(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
