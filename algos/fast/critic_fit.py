"""The critics' fit: a hand-written regression gradient on the stacked layout, and Adam on it.

:func:`fit_critics` is what the training loop calls; its plain version (autograd on the MSE and
``optimizer.step()``) is kept in ``tests/test_networks_fit.py`` and compared with this one there.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from algos.fast.adam import adam_settings, flat_adam_from, write_adam_state
from algos.fast.stacked import StackedLayout, tanh_backward
from algos.networks import CriticEnsemble


class _Minibatch(NamedTuple):
    """The views and buffers one minibatch step works in, built once (the shuffled data changes in place)."""

    inputs: torch.Tensor  # (obs_dim + 1, B): shuffled observations, ones row last
    first_pre: torch.Tensor  # pre[0] as (K * out, B), the first layer's mm output, and transposed
    first_pre_t: torch.Tensor
    negative_targets: torch.Tensor  # -y, shaped like the output layer's z: (K, 1, B), or (K, B) without hidden layers
    scale: float  # 2 / B
    pre: list[torch.Tensor]  # per layer (K, out, B): z, then in backward dL/dz of that layer
    pre_t: list[torch.Tensor]  # the same, transposed (K, B, out)
    hidden: list[torch.Tensor]  # per hidden layer (K, out + 1, B): tanh(z) and a ones row, the next layer's input
    tanh: list[torch.Tensor]  # tanh(z) part of ``hidden``, (K, out, B)



class EnsembleRegression(StackedLayout):
    """The critics' regression on one batch, laid out for a hand-written fit (:func:`fit_critics`).

    Why it exists: the critics are tiny, so fitting them with autograd and ``torch.optim.Adam`` is
    all per-call overhead. SafeHopperVelocity-v0 (11 observations, 2 critics of (64, 64), 20,000
    samples, 10 epochs of 128 = 1,570 steps) spent ~1.6 ms a minibatch step, ~2.5 s an iteration,
    as long as collecting the batch: forward ~0.3 ms, autograd backward ~0.45 ms, Adam ~0.5 ms, the
    rest indexing and ``zero_grad``. Here the gradient is written out (no graph), every product
    writes into a preallocated buffer through views made once, and Adam updates one flat tensor
    (:class:`algos.fast.adam.FlatAdam`): 12 calls for the gradient and 7 for Adam (timings in :func:`fit_critics`).

    The loss is the one ``fit_critics`` always had, the sum over critics of each critic's MSE,
    ``L = sum_k 1/B sum_j (V_k(s_j) - y_kj)^2``, so ``dL/dV_k(s_j) = 2 (V_k(s_j) - y_kj) / B``; for
    a layer ``z = W^T a + b`` the chain rule gives ``dW = a dz^T``, ``db = sum_j dz``, ``da = W dz``,
    and through ``a = tanh(z)``, ``dz = da (1 - a^2)``.

    Layout: samples are columns. A layer's weight (in, out) and bias (1, out) are stored stacked as
    one (in + 1, out) matrix, bias last, and a layer's input carries a last row of ones, so that one
    matrix product gives ``W^T a + b`` and one gives ``dW`` and ``db`` together. The first layer's
    input is the same for all K critics, so its K matrices sit side by side, (in + 1, K * out), and
    it is one ``mm``; the later layers are (K, in + 1, out), batched over the critics with ``bmm``.
    :attr:`parameters` and :attr:`gradient` are the flat tensors behind those views;
    :meth:`flatten` and :meth:`unflatten` convert tensors shaped like ``critics.parameters()``
    (e.g. Adam's moments) to and from that layout.
    """

    def __init__(self, critics: CriticEnsemble, observations: torch.Tensor, targets: torch.Tensor):
        """Copies the critics' parameters and the batch, observations (B, obs_dim) and targets (B, K)."""
        parameters = list(critics.parameters())
        if [id(p) for p in parameters] != [id(p) for p in (*critics.weights, *critics.biases)]:
            raise ValueError("EnsembleRegression expects the parameters of a CriticEnsemble: its weights, then its biases")
        self.module = critics
        self.num_critics = critics.num_critics
        self.layer_sizes = [(int(w.shape[1]), int(w.shape[2])) for w in critics.weights]  # (in, out)
        self._like = dict(dtype=parameters[0].dtype, device=parameters[0].device)
        total = sum(self.num_critics * (n_in + 1) * n_out for n_in, n_out in self.layer_sizes)
        # All weights and biases, flat, in the stacked layout (what Adam updates), and dL/d them.
        self.parameters = torch.empty(total, **self._like)
        self.gradient = torch.empty_like(self.parameters)
        self._weights = self._stacked_views(self.parameters)
        self._gradients = self._stacked_views(self.gradient)
        self._first_weight_t = self._weights[0].t()  # (K * out, in + 1)
        self._weights_t = [w.transpose(1, 2) for w in self._weights[1:]]  # (K, out, in + 1), forward
        self._weights_in = [w[:, :-1] for w in self._weights[1:]]  # (K, in, out) without the bias, backward
        with torch.no_grad():
            for view, parameter in zip(self.module_views(self.parameters), parameters):
                view.copy_(parameter)

        num_samples, obs_dim = observations.shape
        self._observations = observations.detach().to(**self._like).t().contiguous()  # (obs_dim, N)
        self._targets = targets.detach().to(**self._like).t().contiguous()  # (K, N)
        self._inputs = torch.ones(obs_dim + 1, num_samples, **self._like)  # shuffled, ones row last
        self._negative_targets = torch.empty_like(self._targets)  # shuffled, negated
        self._minibatches: dict[tuple[int, int], _Minibatch] = {}
        self._buffers: dict[int, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}

    def _stacked_views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        views, offset = [], 0
        for i, (n_in, n_out) in enumerate(self.layer_sizes):
            size = self.num_critics * (n_in + 1) * n_out
            shape = (n_in + 1, self.num_critics * n_out) if i == 0 else (self.num_critics, n_in + 1, n_out)
            views.append(flat[offset:offset + size].view(shape))
            offset += size
        return views

    def module_views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``flat`` shaped like ``critics.parameters()``: weights (K, in, out), then biases (K, 1, out)."""
        weights, biases = [], []
        for i, (stacked, (n_in, n_out)) in enumerate(zip(self._stacked_views(flat), self.layer_sizes)):
            if i == 0:
                stacked = stacked.view(n_in + 1, self.num_critics, n_out).transpose(0, 1)
            weights.append(stacked[:, :n_in])
            biases.append(stacked[:, n_in:])
        return weights + biases

    def shuffle(self, order: torch.Tensor) -> None:
        """Put sample ``order[j]`` at position j: the minibatch ``start:stop`` is then ``order[start:stop]``."""
        torch.index_select(self._observations, 1, order, out=self._inputs[:-1])
        torch.index_select(self._targets, 1, order, out=self._negative_targets).neg_()

    def _minibatch(self, start: int, stop: int) -> _Minibatch:
        size = stop - start
        if size not in self._buffers:  # one set per minibatch size (the last one may be short)
            pre = [torch.empty(self.num_critics, n_out, size, **self._like) for _, n_out in self.layer_sizes]
            hidden = [torch.ones(self.num_critics, n_out + 1, size, **self._like) for _, n_out in self.layer_sizes[:-1]]
            self._buffers[size] = (pre, hidden)
        pre, hidden = self._buffers[size]
        negative_targets = self._negative_targets[:, start:stop]
        batch = _Minibatch(
            inputs=self._inputs[:, start:stop], first_pre=pre[0].view(-1, size), first_pre_t=pre[0].view(-1, size).t(),
            scale=2.0 / size,
            negative_targets=negative_targets.unsqueeze(1) if len(pre) > 1 else negative_targets,
            pre=pre, pre_t=[z.transpose(1, 2) for z in pre], hidden=hidden, tanh=[a[:, :-1] for a in hidden])
        self._minibatches[(start, stop)] = batch
        return batch

    def minibatch_gradient(self, start: int, stop: int) -> None:
        """:attr:`gradient` = dL/d parameters over the shuffled samples ``start:stop`` (see :meth:`shuffle`)."""
        batch = self._minibatches.get((start, stop)) or self._minibatch(start, stop)
        pre, hidden, tanh, scale, first_pre = batch.pre, batch.hidden, batch.tanh, batch.scale, batch.first_pre
        last = len(pre) - 1
        # Forward. The output layer's product gives dL/dz = 2 (V - y) / B directly: scale * (z - y),
        # as beta * (-y) + alpha * (W^T a + b) with alpha = beta = scale.
        if last == 0:
            torch.addmm(batch.negative_targets, self._first_weight_t, batch.inputs, beta=scale, alpha=scale, out=first_pre)
        else:
            torch.mm(self._first_weight_t, batch.inputs, out=first_pre)  # layer 0 of all critics in one mm
        for i in range(1, last + 1):
            torch.tanh(pre[i - 1], out=tanh[i - 1])
            if i < last:
                torch.bmm(self._weights_t[i - 1], hidden[i - 1], out=pre[i])
            else:
                torch.baddbmm(batch.negative_targets, self._weights_t[i - 1], hidden[i - 1], beta=scale, alpha=scale,
                              out=pre[i])
        # Backward, down to layer 1: dW and db in one product (the ones row), then dL/dz of the layer below.
        for i in range(last, 0, -1):
            torch.bmm(hidden[i - 1], batch.pre_t[i], out=self._gradients[i])
            torch.bmm(self._weights_in[i - 1], pre[i], out=pre[i - 1])
            tanh_backward(pre[i - 1], tanh[i - 1], grad_input=pre[i - 1])
        torch.mm(batch.inputs, batch.first_pre_t, out=self._gradients[0])


def fit_critics(critics: CriticEnsemble, optimizer: torch.optim.Optimizer,
                observations: torch.Tensor, targets: torch.Tensor, epochs: int, minibatch: int,
                generator: torch.Generator) -> float:
    """Regress every critic on its targets, (B, K), with a few epochs of shuffled minibatches.

    ``optimizer`` is a ``torch.optim.Adam`` over ``critics.parameters()``: it keeps the moments and
    the step count (what checkpoints save and restore), and its lr, betas and eps are used; the
    step itself is :class:`algos.fast.adam.FlatAdam` on the gradient of :class:`EnsembleRegression`, the hand-written
    forward and backward (see there for why). The result is autograd + ``optimizer.step()``'s up to
    float32 rounding: the same minibatches (one ``randperm`` of ``generator`` an epoch, the last
    minibatch short), the same loss (the sum over critics of each critic's MSE: the critics share no
    parameter, so this trains each on its own loss), the same Adam.

    Seconds per fit, one torch thread, median of 7 rounds, reference and new alternating on a shared
    2-core machine (``python tests/test_networks_fit.py 7``; the reference is the autograd +
    ``optimizer.step()`` fit this replaced), wall and CPU time agreeing:
    SafeHopperVelocity-v0 (obs 11, 2 critics, (64, 64), 20,000 samples, 10 epochs of 128):
    1.58 -> 0.29 s (5.5x; 0.18 ms a minibatch step); CartPole (obs 4, 3 critics, (128, 128), 4,000
    samples, 5 epochs of 512): 0.156 -> 0.101 s (1.5x); Acrobot (obs 6, same): 0.168 -> 0.102 s
    (1.6x). At (128, 128) and 512 samples a step is mostly the three (128 x 129) x (129 x 512)
    batched products, which autograd runs too. Parameters after one fit differ from the reference's
    by at most 4.2e-7 (Hopper) and 1.2e-7 (CartPole, Acrobot): the gradient's float32 rounding.

    Returns the mean squared error per critic over the batch before fitting (summed over critics).
    """
    parameters = list(critics.parameters())
    adam_settings(optimizer, parameters)  # refuse an optimizer this does not implement before any work
    num_samples = observations.shape[0]
    if targets.shape != (num_samples, critics.num_critics):
        raise ValueError(f"targets must be (samples, critics) = ({num_samples}, {critics.num_critics}), "
                         f"got {tuple(targets.shape)}")
    with torch.no_grad():
        loss_before = float((critics(observations) - targets).pow(2).mean(0).sum())
    if epochs < 1 or num_samples == 0:
        return loss_before  # no step: the optimizer's state stays as it is, as torch's would

    regression = EnsembleRegression(critics, observations, targets)
    adam = flat_adam_from(optimizer, parameters, regression)
    for _ in range(epochs):
        order = torch.randperm(num_samples, generator=generator)
        regression.shuffle(order)
        for start in range(0, num_samples, minibatch):
            regression.minibatch_gradient(start, min(start + minibatch, num_samples))
            adam.step()
    regression.write_parameters()
    write_adam_state(optimizer, parameters, regression, adam)
    return loss_before
