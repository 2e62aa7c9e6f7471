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
from typing import Sequence, Union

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
