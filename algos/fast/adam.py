"""``torch.optim.Adam``'s update on one flat tensor, and the conversions from and to a torch Adam's state."""

from __future__ import annotations

import torch


class FlatAdam:
    """``torch.optim.Adam``'s update, op for op as its default (single-tensor) CPU path, on one flat tensor.

    Why: the default Adam loops over the 2 x layers parameter tensors with ~7 small ops each; on the
    critics' ~10,000 parameters (SafeHopperVelocity-v0) ``optimizer.step()`` took 260-390 us, the same
    ops on one flat tensor 33-40 us (one thread, loaded machine). ``torch._fused_adam_`` on the flat
    tensor would be ~12 us, but it is private and rounds differently (``Adam(fused=True)``: 3.7e-7 in
    the parameters after one iteration); this update gives exactly torch's default Adam's float32
    numbers on the same gradients. Only plain Adam: no weight decay, amsgrad or maximize.
    """

    def __init__(self, parameters: torch.Tensor, gradient: torch.Tensor, exp_avg: torch.Tensor,
                 exp_avg_sq: torch.Tensor, step: float, lr: float, betas: tuple[float, float], eps: float):
        self.parameters, self.gradient = parameters, gradient
        self.exp_avg, self.exp_avg_sq = exp_avg, exp_avg_sq
        self.step_count = float(step)
        """Steps taken so far (torch keeps it as a float32 tensor; exact up to 2^24 steps)."""
        self.lr, (self.beta1, self.beta2), self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        # Python-float operands become a tensor on every call; 0-dim tensors of the parameters' dtype
        # are the same numbers (torch rounds the scalar to that dtype too) without that cost.
        scalar = dict(dtype=parameters.dtype, device=parameters.device)
        self._beta2 = torch.tensor(self.beta2, **scalar)
        self._eps = torch.tensor(self.eps, **scalar)
        self._bias_correction2_sqrt = torch.tensor(1.0, **scalar)
        self._denom = torch.empty_like(parameters)

    def step(self) -> None:
        """One Adam step of :attr:`parameters` along :attr:`gradient` (Kingma & Ba 2015, Algorithm 1)."""
        self.step_count += 1
        self.exp_avg.lerp_(self.gradient, 1 - self.beta1)
        self.exp_avg_sq.mul_(self._beta2).addcmul_(self.gradient, self.gradient, value=1 - self.beta2)
        bias_correction1 = 1 - self.beta1 ** self.step_count
        bias_correction2 = 1 - self.beta2 ** self.step_count
        self._bias_correction2_sqrt.fill_(bias_correction2 ** 0.5)
        torch.sqrt(self.exp_avg_sq, out=self._denom)
        self._denom.div_(self._bias_correction2_sqrt).add_(self._eps)
        self.parameters.addcdiv_(self.exp_avg, self._denom, value=-self.lr / bias_correction1)


def adam_settings(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                   caller: str = "fit_critics") -> dict:
    """lr, betas and eps of a plain Adam over exactly ``parameters``; ValueError for anything else."""
    groups = optimizer.param_groups
    if not isinstance(optimizer, torch.optim.Adam) or len(groups) != 1 \
            or [id(p) for p in groups[0]["params"]] != [id(p) for p in parameters]:
        raise ValueError(f"{caller} needs torch.optim.Adam(module.parameters(), lr=...), one group over the "
                         f"module's parameters in order; got {type(optimizer).__name__} with {len(groups)} group(s)")
    group = groups[0]
    unsupported = [name for name in ("weight_decay", "amsgrad", "maximize", "differentiable") if group.get(name)]
    if unsupported:
        raise ValueError(f"{caller} implements plain Adam; the optimizer sets {', '.join(unsupported)}: "
                         f"build it as torch.optim.Adam(module.parameters(), lr=...)")
    lr, (beta1, beta2) = group["lr"], group["betas"]
    return {"lr": float(lr), "betas": (float(beta1), float(beta2)), "eps": float(group["eps"])}



def flat_adam_from(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                   regression, caller: str = "fit_critics") -> FlatAdam:
    """A FlatAdam on ``regression``'s flat ``parameters`` and ``gradient`` that starts from ``optimizer``'s
    state and settings (``regression``: an :class:`EnsembleRegression` or ``ppo.SurrogateGradient``)."""
    settings = adam_settings(optimizer, parameters, caller)
    states = [optimizer.state[p] for p in parameters]
    steps = {float(state["step"]) if state else 0.0 for state in states}
    if len(steps) != 1:
        raise ValueError(f"the optimizer's parameters are at different Adam steps {sorted(steps)}; "
                         f"{caller} expects one step count for all (a fresh or checkpointed Adam)")
    moments = [regression.flatten([state[key] if state else torch.zeros_like(p) for state, p in zip(states, parameters)])
               for key in ("exp_avg", "exp_avg_sq")]
    return FlatAdam(regression.parameters, regression.gradient, *moments, steps.pop(), **settings)


def write_adam_state(optimizer: torch.optim.Optimizer, parameters: list[torch.nn.Parameter],
                     regression, adam: FlatAdam) -> None:
    """``adam``'s moments and step back into ``optimizer``, as torch.optim.Adam keeps them (a float32 step)."""
    for p, exp_avg, exp_avg_sq in zip(parameters, regression.unflatten(adam.exp_avg), regression.unflatten(adam.exp_avg_sq)):
        state = optimizer.state[p]
        if state:  # in place, as torch's own step updates them
            state["step"].fill_(adam.step_count)
            state["exp_avg"].copy_(exp_avg)
            state["exp_avg_sq"].copy_(exp_avg_sq)
        else:
            step_dtype = torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
            optimizer.state[p] = {"step": torch.tensor(adam.step_count, dtype=step_dtype), "exp_avg": exp_avg,
                                  "exp_avg_sq": exp_avg_sq}
