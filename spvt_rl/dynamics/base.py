"""The contract every known dynamics model f fulfils."""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor


class Dynamics(ABC):
    """A discrete-time system s' = f(s, u) in SI units, batched over the first dimension.

    `step` is the concrete map (differentiable). `step_bounds` is its sound interval extension:
    for every s in [s_lo, s_hi] and u in [u_lo, u_hi] (elementwise), step(s, u) lies in the
    returned box. It is built from interval arithmetic (`spvt_rl.dynamics.interval`), never from
    corner evaluation, and is differentiable with respect to its inputs.
    """

    state_dim: int
    action_dim: int
    dt: float

    @abstractmethod
    def step(self, s: Tensor, u: Tensor) -> Tensor:
        """Next state for states `s` [B, state_dim] and physical actions `u` [B, action_dim]."""

    @abstractmethod
    def step_bounds(
        self, s_lo: Tensor, s_hi: Tensor, u_lo: Tensor, u_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Box [lo, hi] containing step(s, u) for all s, u in the given boxes."""
