"""Fast paths of the trainers, apart from the algorithms they speed up.

The networks are tiny, so autograd and ``torch.optim.Adam`` spend most of their time in per-call
overhead. These modules write the same computations out on preallocated flat tensors:

- :mod:`algos.fast.stacked`: the flat parameter layout the hand-written gradients share;
- :mod:`algos.fast.adam`: :class:`FlatAdam`, ``torch.optim.Adam``'s update op for op on one tensor;
- :mod:`algos.fast.critic_fit`: the critics' regression gradient and :func:`fit_critics`;
- :mod:`algos.fast.ppo_gradient`: PPO's clipped-surrogate gradient.

Each is tested against the plain autograd version it replaces (``tests/test_networks_fit.py``,
``tests/test_ppo.py``): the same numbers up to float32 rounding, and the training loop's numbers
bit for bit across the move.
"""
