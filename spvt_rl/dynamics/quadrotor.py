"""The 12-state quadrotor of the SPVT paper's appendix, one explicit Euler step.

State x = [p, euler, v, omega] (12): position p = (x, y, z) [m] in a world frame with **z up**
(altitude z; the drone task's safety is z in [0.2, 15] m), Euler angles (roll phi, pitch theta,
yaw psi) [rad] of the body-to-world rotation R = Rz(psi) Ry(theta) Rx(phi), world-frame velocity
v [m/s] and body angular rates omega = (p, q, r) [rad/s].

Action u = (F, tau_x, tau_y, tau_z): total thrust F [N] along the body z axis and body torques
[N m]. The physical range is F in [0, f_max] with f_max = 2.5 m g; `max_torque` is a suggested
actuator limit. The *task* maps its normalised controller output in [-1, 1] onto
`action_low`..`action_high` (e.g. F = (a0 + 1) / 2 * f_max, tau_i = a_i * max_torque_i);
this model does not clip.

Continuous dynamics (the paper writes +g e3 for a z-down frame; z up gives -g e3):

    p'     = v
    v'     = -g e3 + R(euler) [0, 0, F] / m
    euler' = T(euler) omega           (T: body rates -> Euler-angle rates, tan/sec of pitch)
    omega' = I^-1 (tau - omega x I omega)

and x_next = x + dt * x' with every right-hand side at the old state.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from spvt_rl.dynamics import interval as iv
from spvt_rl.dynamics.base import Dynamics
from spvt_rl.dynamics.rotation import (
    euler_rates,
    euler_rates_bounds,
    thrust_direction,
    thrust_direction_bounds,
)

STATE_NAMES = (
    "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz",
)  # fmt: skip


class Quadrotor(Dynamics):
    """Rigid-body quadrotor (paper appendix parameters by default)."""

    state_dim = 12
    action_dim = 4

    def __init__(
        self,
        mass: float = 0.468,
        inertia: Sequence[float] = (4.9e-3, 4.9e-3, 8.8e-3),
        gravity: float = 9.81,
        thrust_to_weight: float = 2.5,
        dt: float = 0.02,
        max_torque: Sequence[float] = (0.1, 0.1, 0.05),
    ) -> None:
        if mass <= 0 or dt <= 0 or len(inertia) != 3 or min(inertia) <= 0:
            raise ValueError("quadrotor needs mass > 0, dt > 0 and three positive inertias")
        if len(max_torque) != 3 or min(max_torque) < 0:
            raise ValueError("max_torque must be three non-negative numbers")
        self.mass = float(mass)
        self.inertia = tuple(float(i) for i in inertia)
        self.gravity = float(gravity)
        self.dt = float(dt)
        self.f_max = float(thrust_to_weight) * self.mass * self.gravity
        self.max_torque = tuple(float(t) for t in max_torque)

    def __repr__(self) -> str:
        return f"Quadrotor(m={self.mass}, I={self.inertia}, f_max={self.f_max:.3f}, dt={self.dt})"

    @property
    def hover_thrust(self) -> float:
        return self.mass * self.gravity

    @property
    def action_low(self) -> Tensor:
        return torch.tensor([0.0, *(-t for t in self.max_torque)])

    @property
    def action_high(self) -> Tensor:
        return torch.tensor([self.f_max, *self.max_torque])

    # coefficients of the gyroscopic term: omega' = tau / I + c * (products of rates)
    @property
    def _gyro(self) -> tuple[float, float, float]:
        ix, iy, iz = self.inertia
        return (iy - iz) / ix, (iz - ix) / iy, (ix - iy) / iz

    def step(self, s: Tensor, u: Tensor) -> Tensor:
        if s.ndim != 2 or s.shape[1] != 12 or u.shape != (s.shape[0], 4):
            raise ValueError(
                f"quadrotor step expects s [B, 12] and u [B, 4], got {tuple(s.shape)}, "
                f"{tuple(u.shape)}"
            )
        euler, vel, omega = s[:, 3:6], s[:, 6:9], s[:, 9:12]
        thrust, tau = u[:, 0:1], u[:, 1:4]
        acc = thrust_direction(euler) * (thrust / self.mass)
        acc = acc - torch.tensor([0.0, 0.0, self.gravity], dtype=s.dtype, device=s.device)
        p, q, r = omega.unbind(-1)
        cx, cy, cz = self._gyro
        inv_i = torch.tensor([1.0 / i for i in self.inertia], dtype=s.dtype, device=s.device)
        omega_dot = tau * inv_i + torch.stack([cx * q * r, cy * p * r, cz * p * q], dim=-1)
        deriv = torch.cat([vel, euler_rates(euler, omega), acc, omega_dot], dim=1)
        return s + self.dt * deriv

    def step_bounds(
        self, s_lo: Tensor, s_hi: Tensor, u_lo: Tensor, u_hi: Tensor
    ) -> tuple[Tensor, Tensor]:
        iv.check_box(s_lo, s_hi, 12, "quadrotor state box")
        iv.check_box(u_lo, u_hi, 4, "quadrotor action box")
        x = iv.columns(s_lo, s_hi)
        u = iv.columns(u_lo, u_hi)
        pos, euler, vel, (p, q, r) = x[0:3], x[3:6], x[6:9], x[9:12]
        thrust, tau = u[0], u[1:4]
        dt = self.dt

        direction = thrust_direction_bounds(*euler)
        accel = iv.scale(thrust, 1.0 / self.mass)
        acc = [accel * d for d in direction]
        acc[2] = acc[2] - self.gravity
        rates = euler_rates_bounds(euler[0], euler[1], p, q, r)
        cx, cy, cz = self._gyro
        gyro = [iv.scale(q * r, cx), iv.scale(p * r, cy), iv.scale(p * q, cz)]
        omega_dot = [iv.scale(t, 1.0 / i) + g for t, i, g in zip(tau, self.inertia, gyro)]

        nxt = [
            *(a + iv.scale(b, dt) for a, b in zip(pos, vel)),
            *(a + iv.scale(b, dt) for a, b in zip(euler, rates)),
            *(a + iv.scale(b, dt) for a, b in zip(vel, acc)),
            *(a + iv.scale(b, dt) for a, b in zip((p, q, r), omega_dot)),
        ]
        box = iv.stack(nxt, dim=1)
        return box.lo, box.hi


__all__ = ["STATE_NAMES", "Quadrotor"]
