"""The batched linear layer of every network ensemble in the package (critic ensemble and dynamics model).

All members of an ensemble run in one call: the layer holds stacked weights ``(n_members, in, out)``
and applies them with :func:`torch.baddbmm`, which on the CPU is much faster than a loop over members.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn


class EnsembleLinear(nn.Module):
    """``n_members`` independent linear layers applied as one batched matrix product.

    :param n_members: number of members
    :param in_features: input size of each member
    :param out_features: output size of each member
    :param weight_decay: coefficient of ``½‖W‖²`` in :meth:`decay_loss`
    :param init_std: ``None`` initialises weights and biases like ``nn.Linear`` (uniform in
        ``±1/sqrt(in)``); a float draws the weights from a normal of this std (``trunc_normal_``, cut
        at ±2) and sets the biases to 0 (MBPO's dynamics model)
    """

    def __init__(
        self,
        n_members: int,
        in_features: int,
        out_features: int,
        weight_decay: float = 0.0,
        init_std: float | None = None,
    ) -> None:
        super().__init__()
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight_decay = weight_decay
        if init_std is None:
            bound = 1.0 / math.sqrt(in_features)
            self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))
            self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))
        else:
            self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
            self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
            nn.init.trunc_normal_(self.weight, std=init_std)

    def forward(self, x: th.Tensor, members: slice | th.Tensor | None = None) -> th.Tensor:
        """``x``: ``(n, B, in)`` -> ``(n, B, out)`` for the ``n`` members selected by ``members``.

        :param x: one input slice per selected member
        :param members: a slice or index tensor of the members to apply (all when ``None``)
        """
        if members is None:
            return th.baddbmm(self.bias, x, self.weight)
        return th.baddbmm(self.bias[members], x, self.weight[members])

    def decay_loss(self) -> th.Tensor:
        """``weight_decay · ½‖W‖²`` summed over members (TensorFlow's ``l2_loss``, as in MBPO)."""
        return self.weight_decay * 0.5 * (self.weight**2).sum()

    def extra_repr(self) -> str:
        return (
            f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}, "
            f"weight_decay={self.weight_decay}"
        )
