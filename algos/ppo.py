"""PPO-clip as a second policy step behind :class:`algos.trpo.StepTarget`, and PPO-Lag's multipliers.

:func:`ppo_step` (Schulman et al. 2017, "Proximal Policy Optimization Algorithms") follows the same
target as :func:`algos.trpo.trpo_step`: the advantage A = sum_k weights[k] A_k. It maximises the
clipped surrogate (the paper's eq. 7)

    L^CLIP(w) = mean_j min(rho_j A_j, clip(rho_j, 1 - eps, 1 + eps) A_j),   rho_j = pi_w(a_j|s_j) / pi_old(a_j|s_j)

with Adam over shuffled minibatches for up to ``epochs`` passes, and stops early as OmniSafe does
(``omnisafe/algorithms/on_policy/base/policy_gradient.py``, ``_update``): after each full pass, the
mean KL(pi_old || pi_w) over the whole batch is computed and, when it exceeds ``target_kl``, no
further pass is made (the pass that crossed it is kept). The Adam optimiser is the caller's, so its
moments persist across iterations and go into the checkpoint (:func:`make_policy_optimizer`).

:class:`LagrangeWeighting` is PPO-Lag's rule (Ray, Achiam & Amodei 2019, "Benchmarking Safe
Exploration"; OmniSafe ``omnisafe/common/lagrange.py``): each lambda_i takes one Adam step on the
loss -lambda_i (J_i - d_i), i.e. dual ascent on J_i - d_i, and is clamped at 0; then the step follows
(A_0 - sum_i lambda_i A_i) / (1 + sum_i lambda_i) (OmniSafe ``ppo_lag.py``, ``_compute_adv_surrogate``).
It is a rule of its own rather than :class:`algos.pdo.PDOWeighting` because Adam's normalised step
behaves differently from PDO's plain projected step: lambda moves by about ``lambda_lr`` per
iteration whatever the size of the violation, where PDO moves by dual_lr (J_i - d_i).

Defaults are OmniSafe's ``configs/on-policy/PPOLag.yaml``: clip 0.2, update_iters 40 (epochs),
batch_size 64 (minibatch), target_kl 0.02 (kl_early_stop True), max_grad_norm 40.0, actor lr 3e-4,
entropy_coef 0.0 (so no entropy bonus here); lagrange_cfgs: lagrangian_multiplier_init 0.001,
lambda_lr 0.035, lambda_optimizer Adam.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import nn

from algos.networks import Policy, StackedLayout, _tanh_backward
from algos.pdo import lagrangian_target, lambda_columns
from algos.trpo import FlatAdam, PolicyBatch, StepTarget, flat_adam_from, write_adam_state

PPO_CLIP = 0.2  # OmniSafe PPOLag.yaml, algo_cfgs.clip
PPO_EPOCHS = 40  # algo_cfgs.update_iters
PPO_MINIBATCH = 64  # algo_cfgs.batch_size
PPO_TARGET_KL = 0.02  # algo_cfgs.target_kl
PPO_MAX_GRAD_NORM = 40.0  # algo_cfgs.max_grad_norm
PPO_LR = 3e-4  # model_cfgs.actor.lr
LAGRANGE_LR = 0.035  # lagrange_cfgs.lambda_lr
LAGRANGE_INIT = 0.001  # lagrange_cfgs.lagrangian_multiplier_init


def make_policy_optimizer(policy: Policy, lr: float = PPO_LR) -> torch.optim.Adam:
    """The policy's Adam optimiser for :func:`ppo_step`; keep it across iterations and checkpoint it."""
    return torch.optim.Adam(policy.parameters(), lr=lr)


def clipped_surrogate(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
                      clip: float) -> torch.Tensor:
    """L^CLIP: mean of min(rho A, clip(rho, 1 - clip, 1 + clip) A) with rho = exp(log_prob - old_log_prob)."""
    ratio = torch.exp(log_prob - old_log_prob)
    return torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages).mean()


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
    the layout is :class:`algos.networks.EnsembleRegression`'s: 27-32 calls for the gradient, 8 for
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
    :meth:`unflatten` (Adam's moments, :func:`algos.trpo.flat_adam_from`) and by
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
        # making a tensor of them on every call (as trpo.FlatAdam).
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
            _tanh_backward(pre[i - 1], tanh[i - 1], grad_input=pre[i - 1])
            grad_z, grad_z_t, scale = pre[i - 1], batch.pre_t[i - 1], 1.0
        torch.addmm(self._gradients[0], batch.inputs, grad_z_t, beta=0, alpha=scale, out=self._gradients[0])


class PPOInfo(NamedTuple):
    surrogate: float
    """Surrogate objective at the old policy (the mean weighted advantage), before the update."""
    improvement: float
    """Clipped surrogate on the whole batch after the update minus before."""
    kl: float
    """Mean KL(pi_old || pi_new) over the batch after the last pass."""
    epochs: int
    """Passes over the batch actually made (fewer than asked when the KL stopped them)."""
    stopped_early: bool
    """Whether the KL exceeded target_kl (after the pass counted in ``epochs``)."""
    clip_fraction: float
    """Fraction of the batch whose ratio lies outside [1 - clip, 1 + clip] after the update."""


def ppo_step(policy: Policy, batch: PolicyBatch, target: StepTarget, optimizer: torch.optim.Optimizer,
             generator: torch.Generator, clip: float = PPO_CLIP, epochs: int = PPO_EPOCHS,
             minibatch: int = PPO_MINIBATCH, target_kl: Optional[float] = PPO_TARGET_KL,
             max_grad_norm: Optional[float] = PPO_MAX_GRAD_NORM) -> PPOInfo:
    """Up to ``epochs`` passes of Adam on -L^CLIP towards ``batch.advantages @ target.weights``.

    Each pass shuffles the batch with ``generator`` and takes one optimiser step per minibatch of
    ``minibatch`` samples (the last one may be smaller), clipping the gradient's norm at
    ``max_grad_norm`` (None: no clipping). After each pass, the mean KL from the old policy over the
    whole batch is compared with ``target_kl`` (None: never stop early). ``target.preserve_reward``
    (CRPO's projected rectification, a property of the natural-gradient direction) is not supported.

    ``optimizer`` is a ``torch.optim.Adam`` over ``policy.parameters()`` (:func:`make_policy_optimizer`):
    it keeps the moments and the step count (what checkpoints save and restore), and its lr, betas
    and eps are used; the step itself is :class:`algos.trpo.FlatAdam` on the gradient of
    :class:`SurrogateGradient`, the hand-written forward and backward (see there for why). The
    result is autograd + ``clip_grad_norm_`` + ``optimizer.step()``'s up to float32 rounding: the same
    minibatches (one ``randperm`` of ``generator`` a pass, the last minibatch short), the same loss
    and tie rule of ``torch.min`` / ``torch.clamp``, the same clipping and Adam, the same KL stop.

    Seconds per ppo_step, one torch thread, median of 7 rounds, the autograd step this replaced and
    this one alternating on a shared 2-core machine (``python tests/test_ppo.py 7``, which keeps the
    autograd step), 3 passes of minibatch 64, no KL stop, clipping at 40, freshly initialised
    policies; the per-minibatch figure is the whole step's time over its minibatches, so it includes
    each pass's KL on the whole batch (one forward pass, the same in both), wall and CPU time agreeing:
    CartPole (obs 4, 2 actions, (128, 128), 4,000 samples, 189 minibatches): 0.147 -> 0.056 s (2.6x;
    0.78 -> 0.30 ms a minibatch); Acrobot (obs 6, 3 actions, same): 0.142 -> 0.055 s (2.6x; 0.75 ->
    0.29 ms); SafeHopperVelocity-v0's shape (obs 11, action 3, (64, 64), 20,000 samples, 939
    minibatches): 0.617 -> 0.204 s (3.0x; 0.66 -> 0.22 ms). The minibatch step alone (gradient,
    clipping, Adam) is ~0.17 ms at CartPole's shape and ~0.12 ms at Hopper's. Parameters after those
    3 passes differ from the autograd step's by at most 1.4e-7 (CartPole), 6e-8 (Acrobot), 2.1e-7
    (Hopper); a single minibatch gradient is within ~2e-5 of the largest entry of each tensor of
    autograd's float32 one, as far as autograd's is from float64 (1e-10 apart in float64). From a
    policy perturbed far from its initialisation with random advantages (ratios far outside the clip
    range, a chaotic fit), both float32 steps end up ~5e-3 from the float64 step, and from each other.
    """
    if target.preserve_reward or target.preserve_costs:
        raise ValueError("ppo_step cannot preserve the reward or the costs (CRPO rectification='projected'); "
                         "use trpo_step")
    obs, actions = batch.observations, batch.actions
    weights = torch.as_tensor(target.weights, dtype=batch.advantages.dtype)
    advantages = batch.advantages @ weights
    with torch.no_grad():
        old_params = policy.distribution_params(obs)
        old_log_prob = policy.log_prob_of(old_params, actions)  # pi_old = pi_{w_t}
    surrogate_before = float(advantages.mean())  # rho = 1 at the old policy
    params = list(policy.parameters())
    num_samples = obs.shape[0]
    epochs_run, kl, stopped_early = 0, 0.0, False
    # optimizer.zero_grad / backward / clip_grad_norm_ / optimizer.step, written out on flat tensors.
    surrogate = SurrogateGradient(policy, obs, actions, old_log_prob, advantages, clip)
    adam: FlatAdam = flat_adam_from(optimizer, params, surrogate, "ppo_step")
    for _ in range(epochs):
        order = torch.randperm(num_samples, generator=generator)
        surrogate.shuffle(order)
        for start in range(0, num_samples, minibatch):
            surrogate.minibatch_gradient(start, min(start + minibatch, num_samples))
            if max_grad_norm is not None:
                surrogate.clip_gradient_norm(max_grad_norm)
            adam.step()
        epochs_run += 1
        surrogate.write_parameters()  # the policy holds the pass's result (for the KL, and on return)
        with torch.no_grad():
            kl = float(policy.kl(obs, old_params))
        if target_kl is not None and kl > target_kl:  # OmniSafe: checked once per pass, on the whole batch
            stopped_early = True
            break
    write_adam_state(optimizer, params, surrogate, adam)
    with torch.no_grad():
        log_prob = policy.log_prob(obs, actions)
        surrogate_after = float(clipped_surrogate(log_prob, old_log_prob, advantages, clip))
        ratio = torch.exp(log_prob - old_log_prob)
        clip_fraction = float(((ratio - 1.0).abs() > clip).double().mean())
    return PPOInfo(surrogate_before, surrogate_after - surrogate_before, kl, epochs_run, stopped_early,
                   clip_fraction)


class LagrangeWeighting:
    """PPO-Lag's rule: weights (1, -lambda) / (1 + sum lambda), each lambda_i by Adam on -lambda_i (J_i - d_i).

    Adam (Kingma & Ba 2015, Algorithm 1, with torch.optim.Adam's defaults betas (0.9, 0.999),
    eps 1e-8 and its arrangement of the bias corrections), then lambda_i <- max(0, lambda_i), as
    OmniSafe's ``Lagrange.update_lagrange_multiplier`` (its moments are not reset by the clamp).
    """

    def __init__(self, cost_names: Sequence[str], cost_limits: np.ndarray, lambda_lr: float = LAGRANGE_LR,
                 initial_lambda: float = LAGRANGE_INIT, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        if not (math.isfinite(lambda_lr) and lambda_lr >= 0):
            raise ValueError(f"lambda_lr must be a non-negative number, got {lambda_lr!r}")
        if not (math.isfinite(initial_lambda) and initial_lambda >= 0):
            raise ValueError(f"initial_lambda must be a non-negative number, got {initial_lambda!r}")
        self.cost_names = tuple(cost_names)
        self.cost_limits = np.asarray(cost_limits, dtype=np.float64)
        self.lambda_lr = float(lambda_lr)
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(eps)
        p = len(self.cost_names)
        self.lambdas = np.full(p, float(initial_lambda))
        self.first_moment = np.zeros(p)
        self.second_moment = np.zeros(p)
        self.steps = 0

    def update(self, estimates: np.ndarray) -> np.ndarray:
        """One Adam step on the loss -lambda . (J - d), then the projection onto lambda >= 0."""
        gradient = -(np.asarray(estimates, dtype=np.float64) - self.cost_limits)
        beta1, beta2 = self.betas
        self.steps += 1
        self.first_moment = beta1 * self.first_moment + (1.0 - beta1) * gradient
        self.second_moment = beta2 * self.second_moment + (1.0 - beta2) * gradient * gradient
        step_size = self.lambda_lr / (1.0 - beta1**self.steps)
        denominator = np.sqrt(self.second_moment) / math.sqrt(1.0 - beta2**self.steps) + self.eps
        self.lambdas = np.maximum(0.0, self.lambdas - step_size * self.first_moment / denominator)
        return self.lambdas

    def target(self, estimates: np.ndarray, rng: np.random.Generator) -> StepTarget:
        self.update(estimates)
        return lagrangian_target(self.lambdas)

    def columns(self) -> dict[str, float | str]:
        return lambda_columns(self.cost_names, self.lambdas)

    def state_dict(self) -> dict:
        return {"lambdas": self.lambdas.tolist(), "first_moment": self.first_moment.tolist(),
                "second_moment": self.second_moment.tolist(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.lambdas = np.asarray(state["lambdas"], dtype=np.float64)
        self.first_moment = np.asarray(state["first_moment"], dtype=np.float64)
        self.second_moment = np.asarray(state["second_moment"], dtype=np.float64)
        self.steps = int(state["steps"])
