"""PPO's clipped-surrogate gradient written out on the stacked layout (:func:`algos.ppo.ppo_step` uses it).

Its plain version (autograd, ``clip_grad_norm_`` and ``optimizer.step()``) is kept in
``tests/test_ppo.py`` and compared with this one there.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import nn

from algos.fast.stacked import StackedLayout, tanh_backward
from algos.networks import Policy


class _Minibatch(NamedTuple):
    """The views and buffers one minibatch step works in, built once (the shuffled data changes in place)."""

    inputs: torch.Tensor  # (obs_dim + 1, B): shuffled observations, ones row last
    actions: torch.Tensor  # (1, B) int64 (categorical) or (action_dim, B) (Gaussian), shuffled
    onehot: Optional[torch.Tensor]  # (num_actions, B) one-hot of the actions (categorical), shuffled
    minus_ones: Optional[torch.Tensor]  # (action_dim, B) of -1 (Gaussian): z^2 - 1 is addcmul(-1, z, z)
    offset: torch.Tensor  # (1, B): -old log-prob (categorical), -old log-prob - d (1 + log 2 pi) / 2 (Gaussian)
    advantages: torch.Tensor  # (1, B)
    scale: float  # 1 / B (categorical) or -1 / B (Gaussian), the sign and size of dL/dz the head leaves out
    pre: list[torch.Tensor]  # per hidden layer (out, B): z, then in backward dL/dz of that layer
    pre_t: list[torch.Tensor]  # the same, transposed (B, out)
    hidden: list[torch.Tensor]  # per hidden layer (out + 1, B): tanh(z) and a ones row, the next layer's input
    tanh: list[torch.Tensor]  # tanh(z) part of ``hidden``, (out, B)
    output: torch.Tensor  # (outputs, B): logits / mean, then the head's dL/dz (up to ``scale``)
    output_t: torch.Tensor  # the same, transposed (B, outputs)
    head: torch.Tensor  # (outputs, B): log-softmax (categorical) or z^2 - 1 (Gaussian)
    log_ratio: torch.Tensor  # (1, B) each: log pi(a|s) - old, then (clip(rho) == rho)
    ratio: torch.Tensor  # rho
    clipped: torch.Tensor  # clip(rho, 1 - eps, 1 + eps)
    unclipped_term: torch.Tensor  # rho A
    clipped_term: torch.Tensor  # clip(rho) A, then clip(rho) A - rho A
    weight: torch.Tensor  # f rho A (the class docstring's f)
    weight_vector: torch.Tensor  # the same, (B,)



class SurrogateGradient(StackedLayout):
    """PPO's clipped surrogate on one batch, laid out for a hand-written gradient (:func:`ppo_step`).

    Why it exists: the policies are small, so a minibatch step through autograd is mostly per-op
    overhead. With autograd (backward into flat ``.grad`` views of one tensor) and ``FlatAdam``, a
    step took ~0.7-1.5 ms at minibatch 64 (backward ~0.47 ms, the forward's linear layers, the
    indexing of the minibatch, the loss's dozen small ops), which made PPO-Lag runs 2x (velocity
    tasks) to 15x (CartPole) as long as the TRPO-based ones. Here the gradient is written out (no
    graph), the batch is shuffled once a pass into column-major copies whose minibatches are views,
    every product and elementwise op writes into a preallocated buffer through views made once, and
    the layout is :class:`algos.fast.critic_fit.EnsembleRegression`'s: 27-32 calls for the gradient, 8 for
    the clipping, 7 for Adam (timings in :func:`ppo_step`). At (128, 128) what remains is mostly
    the three (128 x 129) x (129 x 64) products and the two tanh, which autograd runs too.

    The loss is ``-L^CLIP = -1/B sum_j min(rho_j A_j, clip(rho_j, 1 - eps, 1 + eps) A_j)`` with
    ``rho_j = exp(log pi(a_j|s_j) - old_j)``. Its derivative w.r.t. log pi(a_j|s_j) is
    ``-f_j rho_j A_j / B``, where ``f_j`` is what autograd's ``torch.min`` and ``torch.clamp``
    backward give: torch.min sends the gradient to the smaller argument and half to each on a tie,
    and clamp passes it inside [1 - eps, 1 + eps], bounds included. Inside the range both arguments
    are the same float (clip(rho) = rho), so f = 1/2 + 1/2 = 1 (this is every sample of the first
    minibatch of an iteration, where rho = 1); outside it f = 1 where rho A is the smaller, 0 where
    the clipped term is, and 1/2 on an exact float tie (A = 0, or rho within rounding of the bound):
    ``f = heaviside(clip(rho) A - rho A, 1/2) + (clip(rho) == rho) / 2``. Then

    - categorical, log pi(a|s) = log_softmax(z)_a: d/dz = onehot(a) - softmax(z);
    - Gaussian, log pi(a|s) = sum_d (-z_d^2 / 2 - log_std_d - log(2 pi) / 2), z = (a - mean) / std:
      d/dmean = z / std, d/dlog_std = z^2 - 1 (summed over the samples, log_std is shared);

    and through the tanh MLP (:func:`algos.networks.mlp`) for a layer ``z = W^T a + b``:
    ``dW = a dz^T``, ``db = sum_j dz``, ``da = W dz``, and through ``a = tanh(z)``, ``dz = da (1 - a^2)``.

    Layout (as ``EnsembleRegression``'s with one network): samples are columns; a layer's weight
    (in, out) and bias (1, out) are stacked as one (in + 1, out) matrix, bias last, and a layer's
    input carries a ones row, so one ``mm`` gives ``W^T a + b`` and one gives ``dW`` and ``db``.
    The Gaussian's log_std follows the last layer. :attr:`parameters` and :attr:`gradient` are the
    flat tensors behind those views; :meth:`module_views` are views of a flat tensor shaped like
    ``policy.parameters()`` (weights (out, in) are transposed views), used by :meth:`flatten` /
    :meth:`unflatten` (Adam's moments, :func:`algos.fast.adam.flat_adam_from`) and by
    :meth:`clip_gradient_norm`, which takes the norms over the module's own tensors as
    ``torch.nn.utils.clip_grad_norm_`` does.
    """

    def __init__(self, policy: Policy, observations: torch.Tensor, actions: torch.Tensor,
                 old_log_prob: torch.Tensor, advantages: torch.Tensor, clip: float):
        """Copies the policy's parameters and the batch: observations (N, obs_dim), actions (N,) or
        (N, action_dim), the old policy's log-probabilities (N,) and the advantages (N,)."""
        self.module = policy
        self.discrete = bool(policy.discrete)
        network = policy.logits_net if self.discrete else policy.mean_net
        linears = [m for m in network if isinstance(m, nn.Linear)]
        expected = ([] if self.discrete else [policy.log_std]) + [p for linear in linears for p in (linear.weight, linear.bias)]
        if [id(p) for p in policy.parameters()] != [id(p) for p in expected] \
                or len(network) != 2 * len(linears) - 1 or not all(isinstance(m, nn.Tanh) for m in network[1::2]):
            raise ValueError("SurrogateGradient expects a CategoricalPolicy or GaussianPolicy built by networks.mlp")
        self.layer_sizes = [(linear.in_features, linear.out_features) for linear in linears]
        self.clip = float(clip)
        self._like = dict(dtype=expected[0].dtype, device=expected[0].device)
        self.num_outputs = self.layer_sizes[-1][1]
        total = sum((n_in + 1) * n_out for n_in, n_out in self.layer_sizes) + (0 if self.discrete else self.num_outputs)
        self.parameters = torch.empty(total, **self._like)
        self.gradient = torch.empty_like(self.parameters)
        self._weights, self._log_std = self._stacked_views(self.parameters)
        self._gradients, self._log_std_gradient = self._stacked_views(self.gradient)
        self._weights_t = [w.t() for w in self._weights]  # (out, in + 1), forward
        self._weights_in = [w[:-1] for w in self._weights]  # (in, out) without the bias, backward
        # clip_gradient_norm's tensors: the elements of each of the module's weights, biases and log_std
        # (a weight's (in, out) block is its (out, in) tensor transposed: the same elements, contiguous).
        self._norm_views = ([] if self._log_std_gradient is None else [self._log_std_gradient]) \
            + [part for matrix in self._gradients for part in (matrix[:-1], matrix[-1])]
        with torch.no_grad():
            for view, parameter in zip(self.module_views(self.parameters), policy.parameters()):
                view.copy_(parameter)
        if not self.discrete:
            self._std = torch.empty(self.num_outputs, 1, **self._like)  # exp(log_std), a column
            self._std_vector = self._std[:, 0]
            self._sum_log_std = torch.empty((), **self._like)
        # 0-dim tensors of the parameters' dtype: the numbers torch would round Python floats to, without
        # making a tensor of them on every call (as algos.fast.adam.FlatAdam).
        self._half = torch.tensor(0.5, **self._like)
        self._low, self._high = torch.tensor(1.0 - self.clip, **self._like), torch.tensor(1.0 + self.clip, **self._like)
        self._clip_coefficient = torch.empty((), **self._like)

        num_samples, obs_dim = observations.shape
        self._observations = observations.detach().to(**self._like).t().contiguous()  # (obs_dim, N)
        offset = -old_log_prob.detach().to(**self._like)
        if self.discrete:
            self._actions = actions.detach().long().reshape(1, num_samples)
            self._onehot_source = torch.zeros(self.num_outputs, num_samples, **self._like)
            self._onehot_source.scatter_(0, self._actions, 1.0)
            self._onehot = torch.empty_like(self._onehot_source)
        else:
            self._actions = actions.detach().to(**self._like).t().contiguous()  # (action_dim, N)
            offset -= 0.5 * self.num_outputs * (1.0 + math.log(2 * math.pi))
        self._unshuffled = torch.stack([offset, advantages.detach().to(**self._like)])  # (2, N)
        self._inputs = torch.ones(obs_dim + 1, num_samples, **self._like)  # shuffled, ones row last
        self._shuffled_actions = torch.empty_like(self._actions)
        self._shuffled = torch.empty_like(self._unshuffled)
        self._minibatches: dict[tuple[int, int], _Minibatch] = {}
        self._buffers: dict[int, tuple] = {}

    def _stacked_views(self, flat: torch.Tensor) -> tuple[list[torch.Tensor], Optional[torch.Tensor]]:
        views, offset = [], 0
        for n_in, n_out in self.layer_sizes:
            views.append(flat[offset:offset + (n_in + 1) * n_out].view(n_in + 1, n_out))
            offset += (n_in + 1) * n_out
        return views, None if self.discrete else flat[offset:]

    def module_views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``flat`` shaped like ``policy.parameters()``: [log_std,] then per layer weight (out, in), bias (out,)."""
        stacked, log_std = self._stacked_views(flat)
        views = [] if log_std is None else [log_std]
        for matrix in stacked:
            views += [matrix[:-1].t(), matrix[-1]]
        return views

    def shuffle(self, order: torch.Tensor) -> None:
        """Put sample ``order[j]`` at position j: the minibatch ``start:stop`` is then ``order[start:stop]``."""
        torch.index_select(self._observations, 1, order, out=self._inputs[:-1])
        torch.index_select(self._actions, 1, order, out=self._shuffled_actions)
        torch.index_select(self._unshuffled, 1, order, out=self._shuffled)
        if self.discrete:
            torch.index_select(self._onehot_source, 1, order, out=self._onehot)

    def clip_gradient_norm(self, max_norm: float) -> None:
        """``torch.nn.utils.clip_grad_norm_``'s arithmetic on the module's gradient tensors: the norm of
        the per-tensor 2-norms, then every gradient times min(1, max_norm / (norm + 1e-6)) (which torch
        computes as max_norm * reciprocal(norm + 1e-6)). The product is skipped where that factor is
        exactly 1, a multiplication that changes no float (it was ~7 us of a CartPole step)."""
        norms = torch._foreach_norm(self._norm_views, 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        coefficient = torch.add(total, 1e-6, out=self._clip_coefficient).reciprocal_().mul_(max_norm).clamp_(max=1.0)
        if float(coefficient) != 1.0:
            self.gradient.mul_(coefficient)

    def _minibatch(self, start: int, stop: int) -> _Minibatch:
        size = stop - start
        if size not in self._buffers:  # one set per minibatch size (the last one may be short)
            pre = [torch.empty(n_out, size, **self._like) for _, n_out in self.layer_sizes[:-1]]
            hidden = [torch.ones(n_out + 1, size, **self._like) for _, n_out in self.layer_sizes[:-1]]
            output = torch.empty(self.num_outputs, size, **self._like)
            # The Gaussian's z^2 - 1 is computed as -1 + z * z into a buffer of -1s (addcmul).
            minus_ones = None if self.discrete else torch.full((self.num_outputs, size), -1.0, **self._like)
            head = torch.empty(self.num_outputs, size, **self._like)
            rows = torch.empty(6, size, **self._like)
            self._buffers[size] = (pre, hidden, output, minus_ones, head, rows)
        pre, hidden, output, minus_ones, head, rows = self._buffers[size]
        shuffled = self._shuffled[:, start:stop]
        log_ratio, ratio, clipped, unclipped_term, clipped_term, weight = rows.split(1)
        batch = _Minibatch(
            inputs=self._inputs[:, start:stop], actions=self._shuffled_actions[:, start:stop],
            onehot=self._onehot[:, start:stop] if self.discrete else None, minus_ones=minus_ones,
            offset=shuffled[0:1], advantages=shuffled[1:2], scale=(1.0 if self.discrete else -1.0) / size,
            pre=pre, pre_t=[z.t() for z in pre], hidden=hidden, tanh=[a[:-1] for a in hidden], output=output,
            output_t=output.t(), head=head, log_ratio=log_ratio, ratio=ratio, clipped=clipped,
            unclipped_term=unclipped_term, clipped_term=clipped_term, weight=weight, weight_vector=weight[0])
        self._minibatches[(start, stop)] = batch
        return batch

    def minibatch_gradient(self, start: int, stop: int) -> None:
        """:attr:`gradient` = d(-L^CLIP)/d parameters over the shuffled samples ``start:stop`` (see :meth:`shuffle`)."""
        batch = self._minibatches.get((start, stop)) or self._minibatch(start, stop)
        pre, hidden, tanh, output, head = batch.pre, batch.hidden, batch.tanh, batch.output, batch.head
        log_ratio, ratio, clipped, weight = batch.log_ratio, batch.ratio, batch.clipped, batch.weight
        unclipped_term, clipped_term = batch.unclipped_term, batch.clipped_term
        last = len(self._weights) - 1
        # Forward through the MLP: z = W^T a + b with the ones row, a = tanh(z).
        layer_input = batch.inputs
        for i in range(last):
            torch.mm(self._weights_t[i], layer_input, out=pre[i])
            torch.tanh(pre[i], out=tanh[i])
            layer_input = hidden[i]
        torch.mm(self._weights_t[last], layer_input, out=output)
        # log pi(a|s) - old, and for the Gaussian z^2 - 1 (d log pi / d log_std).
        if self.discrete:
            torch._log_softmax(output, 0, False, out=head)
            torch.gather(head, 0, batch.actions, out=log_ratio)
            log_ratio.add_(batch.offset)
        else:
            torch.exp(self._log_std, out=self._std_vector)
            torch.sub(batch.actions, output, out=output)
            output.div_(self._std)  # z = (a - mean) / std
            torch.addcmul(batch.minus_ones, output, output, out=head)  # z^2 - 1
            torch.sum(head, 0, keepdim=True, out=log_ratio)
            torch.sum(self._log_std, 0, out=self._sum_log_std)
            torch.add(batch.offset, log_ratio, alpha=-0.5, out=log_ratio).sub_(self._sum_log_std)
        # The clipped surrogate's weight f rho A (see the class docstring for f).
        torch.exp(log_ratio, out=ratio)
        torch.clamp(ratio, self._low, self._high, out=clipped)
        torch.mul(ratio, batch.advantages, out=unclipped_term)
        torch.mul(clipped, batch.advantages, out=clipped_term)
        torch.eq(ratio, clipped, out=log_ratio)  # 1 inside the clip range (log_ratio is free now)
        clipped_term.sub_(unclipped_term)
        torch.heaviside(clipped_term, self._half, out=weight)
        weight.add_(log_ratio, alpha=0.5).mul_(unclipped_term)
        # The head's dL/dz, up to the factor ``scale`` the products below apply.
        if self.discrete:
            torch.exp(head, out=output)
            output.sub_(batch.onehot).mul_(weight)  # (softmax - onehot) f rho A
        else:
            torch.addmv(self._log_std_gradient, head, batch.weight_vector, beta=0, alpha=batch.scale,
                        out=self._log_std_gradient)
            output.mul_(weight).div_(self._std)  # z / std f rho A
        # Backward, down to layer 1: dW and db in one product (the ones row), then dL/dz of the layer below.
        grad_z, grad_z_t, scale = output, batch.output_t, batch.scale
        for i in range(last, 0, -1):
            torch.addmm(self._gradients[i], hidden[i - 1], grad_z_t, beta=0, alpha=scale, out=self._gradients[i])
            torch.addmm(pre[i - 1], self._weights_in[i], grad_z, beta=0, alpha=scale, out=pre[i - 1])
            tanh_backward(pre[i - 1], tanh[i - 1], grad_input=pre[i - 1])
            grad_z, grad_z_t, scale = pre[i - 1], batch.pre_t[i - 1], 1.0
        torch.addmm(self._gradients[0], batch.inputs, grad_z_t, beta=0, alpha=scale, out=self._gradients[0])
