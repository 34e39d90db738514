"""Relational (coupled) step bounds for the bicycle tasks: the heading update is bounded
together with the steering the controller picks for it.

With an action *box* the heading update psi' = psi + g tan(phi) adds the whole steering range
to the whole heading range, as if the controller's steering were unrelated to the heading it
sees. A corrective controller (phi falls as psi rises) in fact narrows psi'. So the bound pass
also bounds the row y = a + psi / k (k = g * max_steer, a the controller output): CROWN keeps
a's linear dependence on psi until it concretises, and

    psi' = k y + g (tan(phi) - phi),   phi = max_steer * a,

where tan(phi) - phi is increasing on (-pi/2, pi/2), so its range comes from the ends of the
steering box. That argument needs the whole steering box inside (-pi/2, pi/2): a row whose box
leaves it (a controller output outside the range the task maps to its steering, e.g. no final
tanh) takes the plain interval step, whose tan is sound across the asymptote. Otherwise the
result is intersected with the plain interval step: never looser, still sound. d' does not
depend on the action and keeps its interval update.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from spvt_rl.dynamics import interval as iv
from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.dynamics.interval import Interval


class HeadingCoupledStep:
    """Mixin for tasks with `dynamics: PathFollowingBicycle`, `max_steer` and psi at
    condition column 1 (the condition starts with (d, psi) in SI units)."""

    dynamics: PathFollowingBicycle
    max_steer: float
    condition_dim: int

    @property
    def _coupling_gain(self) -> float:
        return self.dynamics.turn_gain * self.max_steer

    def step_coupling(self) -> tuple[Tensor, Tensor] | None:
        """(output index [1], condition weights [1, condition_dim]) of the row a + psi / k;
        None when the steering range reaches tan's asymptote (no coupling then)."""
        if self.max_steer >= 0.5 * math.pi or self._coupling_gain <= 0:
            return None
        weights = torch.zeros(1, self.condition_dim, dtype=torch.float64)
        weights[0, 1] = 1.0 / self._coupling_gain
        return torch.tensor([0]), weights

    def coupled_step_bounds(
        self, lo: Tensor, hi: Tensor, a_lo: Tensor, a_hi: Tensor, y_lo: Tensor, y_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Next state box from the action box and the bounds [y_lo, y_hi] ([B, 1]) of
        a + psi / k over the same state and latent box. Rows whose steering box leaves
        (-pi/2, pi/2) get the plain interval step (see the module docstring)."""
        n_lo, n_hi = self.step_bounds(lo, hi, a_lo, a_hi)
        g = self.dynamics.turn_gain
        linear = iv.scale(Interval(y_lo[:, 0], y_hi[:, 0]), self._coupling_gain)
        phi = iv.scale(Interval(a_lo[:, 0], a_hi[:, 0]), self.max_steer)  # outward rounded
        # tan(phi) - phi is increasing only on one branch: the whole box must lie in it
        # (NaN compares False, so such rows fall back as well)
        monotone = (phi.lo > -0.5 * math.pi) & (phi.hi < 0.5 * math.pi)
        at_lo = iv.tan(Interval(phi.lo, phi.lo)) - Interval(phi.lo, phi.lo)
        at_hi = iv.tan(Interval(phi.hi, phi.hi)) - Interval(phi.hi, phi.hi)
        psi = linear + iv.scale(Interval(at_lo.lo, at_hi.hi), g)
        psi_lo = torch.where(monotone, torch.maximum(n_lo[:, 1], psi.lo), n_lo[:, 1])
        psi_hi = torch.where(monotone, torch.minimum(n_hi[:, 1], psi.hi), n_hi[:, 1])
        return (
            torch.cat([n_lo[:, :1], psi_lo[:, None], n_lo[:, 2:]], dim=1),
            torch.cat([n_hi[:, :1], psi_hi[:, None], n_hi[:, 2:]], dim=1),
        )
