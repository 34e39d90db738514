"""Rotations from Z-Y-X Euler angles (roll phi, pitch theta, yaw psi): concrete and interval.

Convention: body-to-world rotation R = Rz(psi) Ry(theta) Rx(phi) (aerospace yaw-pitch-roll),
world frame z-up. The unit quaternion of R is (qw, qx, qy, qz) with

    qw = cr cp cy + sr sp sy        qx = sr cp cy - cr sp sy
    qy = cr sp cy + sr cp sy        qz = cr cp sy - sr sp cy

(c*, s* = cos, sin of half the roll r, pitch p, yaw y); qw > 0 while |roll|, |pitch|, |yaw| < pi/2
and the sign is never flipped, so the map is continuous in the angles (the drone task's generator
condition uses it). The interval versions bound every entry soundly over a box of angles.
"""

from __future__ import annotations

import torch
from torch import Tensor

from spvt_rl.dynamics import interval as iv
from spvt_rl.dynamics.interval import Interval


def thrust_direction(euler: Tensor) -> Tensor:
    """Third column of R (the body z axis in world coordinates), [B, 3] from euler [B, 3]."""
    phi, theta, psi = euler.unbind(-1)
    cphi, sphi = torch.cos(phi), torch.sin(phi)
    cth, sth = torch.cos(theta), torch.sin(theta)
    cpsi, spsi = torch.cos(psi), torch.sin(psi)
    return torch.stack(
        [cpsi * sth * cphi + spsi * sphi, spsi * sth * cphi - cpsi * sphi, cth * cphi], dim=-1
    )


def thrust_direction_bounds(phi: Interval, theta: Interval, psi: Interval) -> list[Interval]:
    """Interval enclosure of `thrust_direction` (three intervals)."""
    cphi, sphi = iv.cos(phi), iv.sin(phi)
    cth, sth = iv.cos(theta), iv.sin(theta)
    cpsi, spsi = iv.cos(psi), iv.sin(psi)
    sth_cphi = sth * cphi
    return [cpsi * sth_cphi + spsi * sphi, spsi * sth_cphi - cpsi * sphi, cth * cphi]


def euler_rates(euler: Tensor, omega: Tensor) -> Tensor:
    """d(phi, theta, psi)/dt = T(euler) omega for body rates omega = (p, q, r), [B, 3]."""
    phi, theta, _ = euler.unbind(-1)
    p, q, r = omega.unbind(-1)
    cphi, sphi = torch.cos(phi), torch.sin(phi)
    a = q * sphi + r * cphi
    return torch.stack(
        [p + a * torch.tan(theta), q * cphi - r * sphi, a / torch.cos(theta)], dim=-1
    )


def euler_rates_bounds(
    phi: Interval, theta: Interval, p: Interval, q: Interval, r: Interval
) -> list[Interval]:
    """Interval enclosure of `euler_rates` (tan/sec of pitch: infinite at |theta| = pi/2)."""
    cphi, sphi = iv.cos(phi), iv.sin(phi)
    a = q * sphi + r * cphi
    return [p + a * iv.tan(theta), q * cphi - r * sphi, a * iv.sec(theta)]


def quaternion_from_euler(euler: Tensor) -> Tensor:
    """Unit quaternion (qw, qx, qy, qz) of R(euler), [B, 4] from [B, 3]."""
    half = 0.5 * euler
    cr, cp, cy = torch.cos(half).unbind(-1)
    sr, sp, sy = torch.sin(half).unbind(-1)
    return torch.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        dim=-1,
    )


def quaternion_from_euler_bounds(lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Sound box on `quaternion_from_euler` over the Euler box [lo, hi] ([B, 3] -> [B, 4]).

    Every component is clipped to [-1, 1] (unit quaternion), which is sound.
    """
    roll, pitch, yaw = (iv.scale(Interval(lo[:, j], hi[:, j]), 0.5) for j in range(3))
    cr, cp, cy = iv.cos(roll), iv.cos(pitch), iv.cos(yaw)
    sr, sp, sy = iv.sin(roll), iv.sin(pitch), iv.sin(yaw)
    crcp, srsp, srcp, crsp = cr * cp, sr * sp, sr * cp, cr * sp
    comps = [
        crcp * cy + srsp * sy,
        srcp * cy - crsp * sy,
        crsp * cy + srcp * sy,
        crcp * sy - srsp * cy,
    ]
    box = iv.clamp(iv.stack(comps, dim=-1), -1.0, 1.0)
    return box.lo, box.hi
