"""Kinematic path-following model in (cross-track error d, heading error psi).

One explicit Euler step of the authors' CARLA convention (see the reference README), SI units:

    psi' = psi + v * tan(phi) * dt / L
    d'   = d   + v * sin(psi) * dt

with the steering angle phi [rad] as the action. Both updates use the *old* state (the README
writes `sin(psi)`, not `sin(psi')`): d moves with the heading the car had during the step. The
speed v [m/s], wheelbase L [m] and time step dt [s] are parameters (CARLA: 5, 2.5, 0.05; the
taxi/lane/minicity tasks use their own).
"""

from __future__ import annotations

import torch
from torch import Tensor

from spvt_rl.dynamics import interval as iv
from spvt_rl.dynamics.base import Dynamics
from spvt_rl.dynamics.interval import Interval


class PathFollowingBicycle(Dynamics):
    """State (d [m], psi [rad]), action phi [rad] (front-wheel steering angle)."""

    state_dim = 2
    action_dim = 1

    def __init__(self, speed: float = 5.0, wheelbase: float = 2.5, dt: float = 0.05) -> None:
        if speed < 0 or wheelbase <= 0 or dt <= 0:
            raise ValueError(
                f"bicycle needs speed >= 0, wheelbase > 0 and dt > 0 "
                f"(got v={speed}, L={wheelbase}, dt={dt})"
            )
        self.speed = float(speed)
        self.wheelbase = float(wheelbase)
        self.dt = float(dt)

    def __repr__(self) -> str:
        return f"PathFollowingBicycle(v={self.speed}, L={self.wheelbase}, dt={self.dt})"

    @property
    def turn_gain(self) -> float:
        """v dt / L: the heading change per unit tan(phi)."""
        return self.speed * self.dt / self.wheelbase

    def step(self, s: Tensor, u: Tensor) -> Tensor:
        if s.ndim != 2 or s.shape[1] != 2 or u.shape != (s.shape[0], 1):
            raise ValueError(
                f"bicycle step expects s [B, 2] and u [B, 1], got {tuple(s.shape)}, "
                f"{tuple(u.shape)}"
            )
        d, psi = s[:, 0], s[:, 1]
        phi = u[:, 0]
        psi_next = psi + self.turn_gain * torch.tan(phi)
        d_next = d + (self.speed * self.dt) * torch.sin(psi)
        return torch.stack([d_next, psi_next], dim=1)

    def step_bounds(
        self, s_lo: Tensor, s_hi: Tensor, u_lo: Tensor, u_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        iv.check_box(s_lo, s_hi, 2, "bicycle state box")
        iv.check_box(u_lo, u_hi, 1, "bicycle action box")
        d, psi = Interval(s_lo[:, 0], s_hi[:, 0]), Interval(s_lo[:, 1], s_hi[:, 1])
        phi = Interval(u_lo[:, 0], u_hi[:, 0])
        psi_next = psi + iv.scale(iv.tan(phi), self.turn_gain)
        d_next = d + iv.scale(iv.sin(psi), self.speed * self.dt)
        box = iv.stack([d_next, psi_next], dim=1)
        return box.lo, box.hi
