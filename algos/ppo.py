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

from algos.networks import Policy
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


class FlatParameters:
    """A module's parameters and gradients as views of two flat tensors, for the length of a ``with``.

    Why: ``ppo_step`` takes an Adam step per minibatch (up to 40 passes over the batch); torch's
    default Adam, ``zero_grad`` and ``clip_grad_norm_`` each loop over the parameter tensors with
    several small ops, which cost more than the minibatch's forward pass at these sizes. With the
    parameters viewing :attr:`parameters` and their ``.grad`` viewing :attr:`gradient` (autograd
    accumulates into an existing ``.grad`` in place), one :class:`algos.trpo.FlatAdam` step and one
    ``zero_`` do the same arithmetic on one tensor each. On exit the values are copied back into
    the parameters' own storage and their ``.grad`` is cleared, so nothing outside sees the views.
    Also the ``regression`` of :func:`algos.trpo.flat_adam_from` (``flatten`` / ``unflatten``).
    """

    def __init__(self, parameters: Sequence[torch.nn.Parameter]):
        self.module_parameters = list(parameters)
        self.shapes = [p.shape for p in self.module_parameters]
        self.sizes = [p.numel() for p in self.module_parameters]
        self.parameters = torch.cat([p.detach().reshape(-1) for p in self.module_parameters])
        self.gradient = torch.zeros_like(self.parameters)
        self._storage: list[torch.Tensor] = []

    def views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """``flat`` cut into views shaped like the parameters, in order."""
        return [chunk.view(shape) for chunk, shape in zip(torch.split(flat, self.sizes), self.shapes)]

    def flatten(self, tensors: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.cat([t.reshape(-1) for t in tensors])

    def unflatten(self, flat: torch.Tensor) -> list[torch.Tensor]:
        return [view.clone() for view in self.views(flat)]

    def __enter__(self) -> "FlatParameters":
        self._storage = [p.data for p in self.module_parameters]
        for parameter, value, gradient in zip(self.module_parameters, self.views(self.parameters), self.views(self.gradient)):
            parameter.data = value
            parameter.grad = gradient
        return self

    def __exit__(self, *exc_info) -> None:
        for parameter, storage in zip(self.module_parameters, self._storage):
            storage.copy_(parameter.data)
            parameter.data = storage
            parameter.grad = None
        self._storage = []

    def clip_gradient_norm(self, max_norm: float) -> None:
        """``torch.nn.utils.clip_grad_norm_`` on the parameters' gradients, op for op: the norm of the
        per-tensor 2-norms, then every gradient times min(1, max_norm / (norm + 1e-6))."""
        norms = torch._foreach_norm(self.views(self.gradient), 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        self.gradient.mul_(torch.clamp(max_norm / (total + 1e-6), max=1.0))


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
    with FlatParameters(params) as flat:
        # optimizer.zero_grad / backward / clip_grad_norm_ / optimizer.step, on the flat tensors.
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
            if target_kl is not None and kl > target_kl:  # OmniSafe: checked once per pass, on the whole batch
                stopped_early = True
                break
        write_adam_state(optimizer, params, flat, adam)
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
