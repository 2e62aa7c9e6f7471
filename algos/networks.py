"""Policies, critics and the observation normaliser.

- :class:`CategoricalPolicy`: softmax over the logits of an MLP, for ``Discrete`` actions (the paper's
  neural softmax policy, hidden (128, 128)).
- :class:`GaussianPolicy`: an MLP mean and a state-independent log standard deviation, for ``Box``.
- :class:`CriticEnsemble`: K independent value MLPs (one per signal: the reward and each cost),
  evaluated and fitted together with batched matrix products. The critics share no parameter;
  stacking their weights only makes one forward pass do the work of K.
- :class:`ObservationNormalizer`: running mean / variance of the observations (float64).

Both policies expose the same small interface the TRPO step needs: ``distribution_params(obs)``
(one forward pass), ``log_prob_of(params, actions)`` and ``kl_of(old_params, params)`` (mean KL from
the frozen old distribution) computed from it, the shortcuts ``log_prob(obs, actions)`` and
``kl(obs, old_params)``, and ``sample(obs, generator)`` / ``mode(obs)`` for acting.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence, Union

import numpy as np
import torch
from torch import nn


def mlp(sizes: Sequence[int], output_gain: float) -> nn.Sequential:
    """Tanh MLP with orthogonal initialisation (gain sqrt(2) hidden, ``output_gain`` last), zero biases."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        linear = nn.Linear(n_in, n_out)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, gain=output_gain if last else math.sqrt(2.0))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class CategoricalPolicy(nn.Module):
    """pi(a|s) = softmax(f_w(s))_a; starts near uniform (small output layer)."""

    discrete = True

    def __init__(self, obs_dim: int, num_actions: int, hidden_sizes: Sequence[int]):
        super().__init__()
        self.logits_net = mlp([obs_dim, *hidden_sizes, num_actions], output_gain=0.01)

    def distribution_params(self, obs: torch.Tensor) -> torch.Tensor:
        """Log-probabilities of every action, (B, A)."""
        return torch.log_softmax(self.logits_net(obs), dim=-1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        probs = torch.softmax(self.logits_net(obs), dim=-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.logits_net(obs).argmax(dim=-1)

    @staticmethod
    def log_prob_of(params: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) from ``distribution_params`` (the log-probabilities)."""
        return params.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def kl_of(old_params: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """Mean over the batch of KL(pi_old(.|s) || pi(.|s)) from both distributions' parameters."""
        return (old_params.exp() * (old_params - params)).sum(-1).mean()

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.log_prob_of(self.distribution_params(obs), actions)

    def kl(self, obs: torch.Tensor, old_params: torch.Tensor) -> torch.Tensor:
        """Mean over the batch of KL(pi_old(.|s) || pi(.|s)); ``old_params`` are old log-probabilities."""
        return self.kl_of(old_params, self.distribution_params(obs))

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        log_probs = self.distribution_params(obs)
        return -(log_probs.exp() * log_probs).sum(-1).mean()


class GaussianPolicy(nn.Module):
    """pi(a|s) = N(mu_w(s), diag(exp(2 log_std))); the env clips actions to its range."""

    discrete = False

    def __init__(self, obs_dim: int, action_dim: int, hidden_sizes: Sequence[int],
                 initial_log_std: float = -0.5):
        super().__init__()
        self.mean_net = mlp([obs_dim, *hidden_sizes, action_dim], output_gain=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(initial_log_std)))

    def distribution_params(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean and log std side by side, (B, 2 * action_dim)."""
        mean = self.mean_net(obs)
        return torch.cat([mean, self.log_std.expand_as(mean)], dim=-1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mean = self.mean_net(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + self.log_std.exp() * noise

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean_net(obs)

    @staticmethod
    def log_prob_of(params: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) from ``distribution_params`` (mean and log std)."""
        mean, log_std = params.chunk(2, dim=-1)
        z = (actions - mean) / log_std.exp()
        return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    @staticmethod
    def kl_of(old_params: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """Mean over the batch of KL(N_old || N) for diagonal Gaussians."""
        old_mean, old_log_std = old_params.chunk(2, dim=-1)
        mean, log_std = params.chunk(2, dim=-1)
        kl = (log_std - old_log_std
              + ((2 * old_log_std).exp() + (old_mean - mean).pow(2)) / (2 * (2 * log_std).exp())
              - 0.5)
        return kl.sum(-1).mean()

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.log_prob_of(self.distribution_params(obs), actions)

    def kl(self, obs: torch.Tensor, old_params: torch.Tensor) -> torch.Tensor:
        return self.kl_of(old_params, self.distribution_params(obs))

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        return (self.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum()


Policy = Union[CategoricalPolicy, GaussianPolicy]


class CriticEnsemble(nn.Module):
    """K independent value networks V_k(s), k = 0 (reward), 1..p (costs), evaluated in one pass.

    Layer l of critic k is ``weights[l][k]`` (in, out) and ``biases[l][k]``; the forward is a batched
    matrix product over k, so fitting K critics costs about as much as fitting one. Because no
    parameter is shared and Adam is elementwise, training the sum of the K losses is the same as
    training each critic on its own loss. Fitting goes through :class:`EnsembleRegression`.
    """

    FORWARD_CHUNK = 2048
    """Samples per pass of :meth:`forward`: a whole batch of 20,000 at once makes (K, 20,000, 64)
    temporaries that miss the cache (and are fresh memory each call); 2,048 at a time took 11 ms
    instead of 19-23 ms (CPU time, SafeHopperVelocity-v0's critics, one thread), same numbers."""

    def __init__(self, obs_dim: int, num_critics: int, hidden_sizes: Sequence[int]):
        super().__init__()
        sizes = [obs_dim, *hidden_sizes, 1]
        self.num_critics = num_critics
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            weight = torch.zeros(num_critics, n_out, n_in)
            if i < len(sizes) - 2:
                for k in range(num_critics):
                    nn.init.orthogonal_(weight[k], gain=math.sqrt(2.0))
            # The output layer starts at zero, so V = 0 until a signal is seen: a batch whose reward
            # is all zero (Acrobot's sparse reward early on) then has advantages exactly zero and
            # the policy takes no step, instead of a full trust-region step along critic noise.
            self.weights.append(nn.Parameter(weight.transpose(1, 2).contiguous()))
            self.biases.append(nn.Parameter(torch.zeros(num_critics, 1, n_out)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Values of every critic, (B, K)."""
        if obs.shape[0] > self.FORWARD_CHUNK:
            return torch.cat([self.forward(chunk) for chunk in obs.split(self.FORWARD_CHUNK)])
        x = obs.unsqueeze(0).expand(self.num_critics, *obs.shape)  # (K, B, obs_dim)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = torch.tanh(x)
        return x.squeeze(-1).transpose(0, 1)


_tanh_backward = torch.ops.aten.tanh_backward.grad_input
"""grad_input = grad_output * (1 - output^2): autograd's own tanh backward, one pass instead of three."""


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


class StackedLayout:
    """A module's parameters as the flat tensor :attr:`parameters` in a layout of a hand-written fit's
    own (:class:`EnsembleRegression`, ``algos.ppo.SurrogateGradient``), which defines
    :meth:`module_views`; the conversions to and from the module's own tensors are the same for both.
    """

    module: nn.Module
    parameters: torch.Tensor

    def module_views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``flat`` shaped like ``module.parameters()``, in that order."""
        raise NotImplementedError

    def flatten(self, tensors: Sequence[torch.Tensor]) -> torch.Tensor:
        """Tensors shaped like ``module.parameters()`` (in that order) as one flat tensor in the layout."""
        flat = torch.empty_like(self.parameters)
        for view, tensor in zip(self.module_views(flat), tensors, strict=True):
            view.copy_(tensor)
        return flat

    def unflatten(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """The inverse of :meth:`flatten`: contiguous copies shaped like ``module.parameters()``."""
        return [view.clone(memory_format=torch.contiguous_format) for view in self.module_views(flat)]

    def write_parameters(self) -> None:
        """Copy :attr:`parameters` into the module."""
        with torch.no_grad():
            for parameter, view in zip(self.module.parameters(), self.module_views(self.parameters)):
                parameter.copy_(view)


class EnsembleRegression(StackedLayout):
    """The critics' regression on one batch, laid out for a hand-written fit (``trpo.fit_critics``).

    Why it exists: the critics are tiny, so fitting them with autograd and ``torch.optim.Adam`` is
    all per-call overhead. SafeHopperVelocity-v0 (11 observations, 2 critics of (64, 64), 20,000
    samples, 10 epochs of 128 = 1,570 steps) spent ~1.6 ms a minibatch step, ~2.5 s an iteration,
    as long as collecting the batch: forward ~0.3 ms, autograd backward ~0.45 ms, Adam ~0.5 ms, the
    rest indexing and ``zero_grad``. Here the gradient is written out (no graph), every product
    writes into a preallocated buffer through views made once, and Adam updates one flat tensor
    (``trpo.FlatAdam``): 12 calls for the gradient and 7 for Adam (timings in ``trpo.fit_critics``).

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
            _tanh_backward(pre[i - 1], tanh[i - 1], grad_input=pre[i - 1])
        torch.mm(batch.inputs, batch.first_pre_t, out=self._gradients[0])


class ObservationNormalizer:
    """Running mean and variance (Chan et al. parallel update) of every observation seen so far.

    ``normalize`` gives (obs - mean) / sqrt(var + eps), clipped to +-10. The statistics change only
    between iterations (``update`` after the policy step), so the observations of one batch are all
    normalised the same way and the batch's old log-probabilities stay exact. Disabled, it is the
    identity.
    """

    CLIP = 10.0

    def __init__(self, obs_dim: int, enabled: bool = True, epsilon: float = 1e-8):
        self.enabled = enabled
        self.epsilon = epsilon
        self.mean = np.zeros(obs_dim)
        self.var = np.ones(obs_dim)
        self.count = 0.0

    def update(self, observations: np.ndarray) -> None:
        if not self.enabled:
            return
        batch = observations.reshape(-1, self.mean.shape[0])
        batch_mean, batch_var, n = batch.mean(0), batch.var(0), batch.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total

    def normalize(self, observations: np.ndarray) -> np.ndarray:
        if not self.enabled or self.count == 0:
            return observations
        scaled = (observations - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.CLIP, self.CLIP)

    def state_dict(self) -> dict:
        return {"enabled": self.enabled, "mean": self.mean.copy(), "var": self.var.copy(),
                "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.enabled = bool(state["enabled"])
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.var = np.asarray(state["var"], dtype=np.float64).copy()
        self.count = float(state["count"])


def make_policy(observation_space, action_space, hidden_sizes: Sequence[int],
                initial_log_std: float = -0.5) -> Policy:
    """The policy for a Gymnasium space: categorical for Discrete, Gaussian for a 1-D Box."""
    from gymnasium import spaces

    obs_dim = int(np.prod(observation_space.shape))
    if isinstance(action_space, spaces.Discrete):
        return CategoricalPolicy(obs_dim, int(action_space.n), hidden_sizes)
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        return GaussianPolicy(obs_dim, int(action_space.shape[0]), hidden_sizes, initial_log_std)
    raise ValueError(f"unsupported action space {action_space}: expected Discrete or a 1-D Box")


def flat_parameters(module: nn.Module) -> torch.Tensor:
    return torch.cat([p.data.reshape(-1) for p in module.parameters()])


def set_flat_parameters(module: nn.Module, flat: torch.Tensor) -> None:
    offset = 0
    for p in module.parameters():
        n = p.numel()
        p.data.copy_(flat[offset:offset + n].view_as(p))
        offset += n
