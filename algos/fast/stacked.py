"""The flat parameter layout shared by the hand-written gradients (critic fit, PPO)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

tanh_backward = torch.ops.aten.tanh_backward.grad_input
"""grad_input = grad_output * (1 - output^2): autograd's own tanh backward, one pass instead of three."""


class StackedLayout:
    """A module's parameters as the flat tensor :attr:`parameters` in a layout of a hand-written fit's
    own (:class:`algos.fast.critic_fit.EnsembleRegression`, :class:`algos.fast.ppo_gradient.SurrogateGradient`), which defines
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
