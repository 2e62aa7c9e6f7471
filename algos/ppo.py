"""PPO-clip as a second policy step behind :class:`algos.core.StepTarget` (PPO-Lag's step).

:func:`ppo_step` (Schulman et al. 2017, "Proximal Policy Optimization Algorithms") follows the same
target as :func:`algos.trpo.trpo_step`: the advantage A = sum_k weights[k] A_k. It maximises the
clipped surrogate (the paper's eq. 7)

    L^CLIP(w) = mean_j min(rho_j A_j, clip(rho_j, 1 - eps, 1 + eps) A_j),   rho_j = pi_w(a_j|s_j) / pi_old(a_j|s_j)

with Adam over shuffled minibatches for up to ``epochs`` passes, and stops early as OmniSafe does
(``omnisafe/algorithms/on_policy/base/policy_gradient.py``, ``_update``): after each full pass, the
mean KL(pi_old || pi_w) over the whole batch is computed and, when it exceeds ``target_kl``, no
further pass is made (the pass that crossed it is kept). The Adam optimiser is the caller's, so its
moments persist across iterations and go into the checkpoint (:func:`make_policy_optimizer`).

Defaults are OmniSafe's ``configs/on-policy/PPOLag.yaml``: clip 0.2, update_iters 40 (epochs),
batch_size 64 (minibatch), target_kl 0.02 (kl_early_stop True), max_grad_norm 40.0, actor lr 3e-4,
entropy_coef 0.0 (so no entropy bonus here). PPO-Lag's multipliers are :mod:`algos.lagrange`'s rule.

Each minibatch step is ``loss.backward(); clip_grad_norm_(...); optimizer.step()`` in substance; it
runs on :class:`algos.fast.ppo_gradient.SurrogateGradient` (the same gradient written out) and
:class:`algos.fast.adam.FlatAdam` (the same Adam on one flat tensor), which make it 2.6-3x faster.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from algos.core import PolicyBatch, StepContext, StepTarget, refuse_request
from algos.fast.adam import FlatAdam, flat_adam_from, write_adam_state
from algos.fast.ppo_gradient import SurrogateGradient
from algos.networks import Policy

PPO_CLIP = 0.2  # OmniSafe PPOLag.yaml, algo_cfgs.clip
PPO_EPOCHS = 40  # algo_cfgs.update_iters
PPO_MINIBATCH = 64  # algo_cfgs.batch_size
PPO_TARGET_KL = 0.02  # algo_cfgs.target_kl
PPO_MAX_GRAD_NORM = 40.0  # algo_cfgs.max_grad_norm
PPO_LR = 3e-4  # model_cfgs.actor.lr


def make_policy_optimizer(policy: Policy, lr: float = PPO_LR) -> torch.optim.Adam:
    """The policy's Adam optimiser for :func:`ppo_step`; keep it across iterations and checkpoint it."""
    return torch.optim.Adam(policy.parameters(), lr=lr)


def clipped_surrogate(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
                      clip: float) -> torch.Tensor:
    """L^CLIP: mean of min(rho A, clip(rho, 1 - clip, 1 + clip) A) with rho = exp(log_prob - old_log_prob)."""
    ratio = torch.exp(log_prob - old_log_prob)
    return torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages).mean()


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
    whole batch is compared with ``target_kl`` (None: never stop early). A variant's request
    (``target.request``, e.g. CRPO's projected rectification, a property of the natural-gradient
    direction) is refused.

    ``optimizer`` is a ``torch.optim.Adam`` over ``policy.parameters()`` (:func:`make_policy_optimizer`):
    it keeps the moments and the step count (what checkpoints save and restore), and its lr, betas
    and eps are used; the step itself is :class:`algos.fast.adam.FlatAdam` on the gradient of
    :class:`algos.fast.ppo_gradient.SurrogateGradient`, the hand-written forward and backward (see there for why). The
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
    refuse_request("ppo_step", target)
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


class PPOStep:
    """:func:`ppo_step` as a :class:`algos.core.PolicyStep`: it owns the policy's Adam across iterations."""

    def __init__(self, policy: Policy, lr: float = PPO_LR, clip: float = PPO_CLIP, epochs: int = PPO_EPOCHS,
                 minibatch: int = PPO_MINIBATCH, target_kl: Optional[float] = PPO_TARGET_KL,
                 max_grad_norm: Optional[float] = PPO_MAX_GRAD_NORM, standardizes_cost_advantages: bool = True):
        self.policy = policy
        self.optimizer = make_policy_optimizer(policy, lr)
        self.clip, self.epochs, self.minibatch = clip, epochs, minibatch
        self.target_kl, self.max_grad_norm = target_kl, max_grad_norm
        self.standardizes_cost_advantages = standardizes_cost_advantages
        self.last: Optional[PPOInfo] = None

    def step(self, batch: PolicyBatch, target: StepTarget, context: StepContext) -> PPOInfo:
        self.last = ppo_step(self.policy, batch, target, self.optimizer, context.generator, self.clip, self.epochs,
                             self.minibatch, self.target_kl, self.max_grad_norm)
        return self.last

    def columns(self) -> dict[str, float | str]:
        if self.last is None:
            return {}
        return {"ppo_epochs": self.last.epochs, "ppo_clip_fraction": self.last.clip_fraction}

    def state_dict(self) -> Optional[dict]:
        return self.optimizer.state_dict()

    def load_state_dict(self, state: Optional[dict]) -> None:
        if state is not None:
            self.optimizer.load_state_dict(state)
