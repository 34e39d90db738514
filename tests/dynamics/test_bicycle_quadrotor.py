"""Bicycle and quadrotor: concrete steps against hand values, sampled interval containment."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.dynamics.quadrotor import Quadrotor
from spvt_rl.dynamics.rotation import (
    quaternion_from_euler,
    quaternion_from_euler_bounds,
    thrust_direction,
)

F64 = torch.float64


def _random_boxes(centre_scale, width_scale, n, seed):
    """n boxes [n, d]: centres U(-c, c), widths log-uniform between 1e-6*w and w."""
    g = torch.Generator().manual_seed(seed)
    c = torch.as_tensor(centre_scale, dtype=F64)
    w = torch.as_tensor(width_scale, dtype=F64)
    d = c.numel()
    centre = (torch.rand(n, d, generator=g, dtype=F64) * 2 - 1) * c
    width = w * 10 ** (-6 * torch.rand(n, d, generator=g, dtype=F64))
    return centre - width / 2, centre + width / 2


def _sample_in(lo, hi, m, seed):
    """[m, n, d] points inside each box, the corners-free interior plus the two extreme ends."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(m, *lo.shape, generator=g, dtype=lo.dtype)
    t[0], t[1] = 0.0, 1.0
    x = lo + t * (hi - lo)
    return torch.minimum(torch.maximum(x, lo), hi)


def _check_containment(dyn, s_lo, s_hi, u_lo, u_hi, m=300, seed=0):
    lo, hi = dyn.step_bounds(s_lo, s_hi, u_lo, u_hi)
    assert lo.shape == s_lo.shape and hi.shape == s_hi.shape
    s = _sample_in(s_lo, s_hi, m, seed)
    u = _sample_in(u_lo, u_hi, m, seed + 1)
    nxt = dyn.step(s.flatten(0, 1), u.flatten(0, 1)).view(m, *s_lo.shape)
    finite = torch.isfinite(nxt)
    outside = finite & ((nxt < lo) | (nxt > hi))
    assert not outside.any(), f"{int(outside.sum())} sampled next states outside step_bounds"
    return lo, hi


# ---- bicycle -------------------------------------------------------------------------------------
def test_bicycle_step_matches_hand_computation():
    dyn = PathFollowingBicycle(speed=5.0, wheelbase=2.5, dt=0.05)
    s = torch.tensor([[0.1, 0.05]], dtype=F64)
    u = torch.tensor([[0.2]], dtype=F64)
    nxt = dyn.step(s, u)
    # psi' = 0.05 + 5 * 0.05 / 2.5 * tan(0.2);  d' = 0.1 + 5 * 0.05 * sin(0.05)  (old psi)
    assert nxt[0, 1].item() == pytest.approx(0.05 + 0.1 * 0.2027100355086725, abs=1e-12)
    assert nxt[0, 0].item() == pytest.approx(0.1 + 0.25 * 0.04997916927067833, abs=1e-12)


@pytest.mark.parametrize(
    ("centre", "width", "phi_centre", "phi_width"),
    [
        ((1.0, 0.2), (0.5, 0.1), 0.3, 0.2),  # CARLA-like: |phi| <= 30 degrees
        ((1.0, 3.0), (2.0, 4.0), 1.0, 2.5),  # psi across pi/2, phi across asymptotes
        ((5.0, 10.0), (1.0, 8.0), 3.0, 1.0),  # wider than a period
    ],
)
def test_bicycle_step_bounds_contain_sampled_steps(centre, width, phi_centre, phi_width):
    dyn = PathFollowingBicycle(speed=7.0, wheelbase=1.9, dt=0.1)
    s_lo, s_hi = _random_boxes(centre, width, 200, seed=3)
    u_lo, u_hi = _random_boxes((phi_centre,), (phi_width,), 200, seed=4)
    _check_containment(dyn, s_lo, s_hi, u_lo, u_hi)


def test_bicycle_point_box_is_tight_and_straddling_box_holds_the_turn():
    dyn = PathFollowingBicycle()
    s = torch.tensor([[0.3, -0.02]], dtype=F64)
    u = torch.tensor([[0.1]], dtype=F64)
    lo, hi = dyn.step_bounds(s, s, u, u)
    assert torch.allclose(lo, dyn.step(s, u), atol=1e-14) and (hi - lo).max() < 1e-14
    # heading box straddling 0: d' must cover both drift directions
    lo, hi = dyn.step_bounds(
        torch.tensor([[0.0, -0.1]], dtype=F64), torch.tensor([[0.0, 0.1]], dtype=F64), u, u
    )
    assert lo[0, 0] <= -0.25 * math.sin(0.1) and hi[0, 0] >= 0.25 * math.sin(0.1)


def test_bicycle_rejects_bad_inputs():
    dyn = PathFollowingBicycle()
    with pytest.raises(ValueError, match="wheelbase"):
        PathFollowingBicycle(wheelbase=0.0)
    with pytest.raises(ValueError, match=r"\[B, 2\]"):
        dyn.step(torch.zeros(3, 3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="above"):
        dyn.step_bounds(torch.ones(1, 2), torch.zeros(1, 2), torch.zeros(1, 1), torch.zeros(1, 1))


# ---- quadrotor -----------------------------------------------------------------------------------
def test_quadrotor_hover_free_fall_and_torque():
    dyn = Quadrotor()
    assert dyn.f_max == pytest.approx(2.5 * 0.468 * 9.81)
    s = torch.zeros(1, 12, dtype=F64)
    s[0, 2] = 5.0
    hover = torch.tensor([[dyn.hover_thrust, 0.0, 0.0, 0.0]], dtype=F64)
    assert torch.allclose(dyn.step(s, hover), s, atol=1e-12)
    fall = dyn.step(s, torch.zeros(1, 4, dtype=F64))
    assert fall[0, 8].item() == pytest.approx(-9.81 * 0.02)  # z up: gravity pulls vz down
    yaw = dyn.step(s, torch.tensor([[dyn.hover_thrust, 0.0, 0.0, 0.01]], dtype=F64))
    assert yaw[0, 11].item() == pytest.approx(0.01 / 8.8e-3 * 0.02)
    # pitched forward (positive pitch) with hover thrust accelerates towards +x
    s[0, 4] = 0.2
    tilted = dyn.step(s, hover)
    assert tilted[0, 6].item() == pytest.approx(0.02 * math.sin(0.2) * 9.81, rel=1e-9)


def test_quadrotor_gyroscopic_term_and_euler_rates():
    dyn = Quadrotor(inertia=(1.0, 2.0, 4.0), dt=0.1)
    s = torch.zeros(1, 12, dtype=F64)
    s[0, 3], s[0, 4] = 0.3, 0.4  # roll, pitch
    s[0, 9:12] = torch.tensor([0.5, -0.2, 0.7], dtype=F64)
    nxt = dyn.step(s, torch.zeros(1, 4, dtype=F64))
    p, q, r = 0.5, -0.2, 0.7
    # omega' = -I^-1 (omega x I omega)
    assert nxt[0, 9].item() == pytest.approx(p + 0.1 * (2.0 - 4.0) / 1.0 * q * r)
    assert nxt[0, 10].item() == pytest.approx(q + 0.1 * (4.0 - 1.0) / 2.0 * p * r)
    assert nxt[0, 11].item() == pytest.approx(r + 0.1 * (1.0 - 2.0) / 4.0 * p * q)
    a = q * math.sin(0.3) + r * math.cos(0.3)
    assert nxt[0, 3].item() == pytest.approx(0.3 + 0.1 * (p + a * math.tan(0.4)))
    assert nxt[0, 4].item() == pytest.approx(0.4 + 0.1 * (q * math.cos(0.3) - r * math.sin(0.3)))
    assert nxt[0, 5].item() == pytest.approx(0.1 * a / math.cos(0.4))


@pytest.mark.parametrize(
    ("angle_centre", "angle_width", "rate_width"),
    [
        (0.3, 0.2, 1.0),  # near hover
        (1.2, 1.5, 4.0),  # pitch box reaching pi/2: tan/sec asymptote
        (3.5, 7.0, 10.0),  # angle boxes wider than a period
    ],
)
def test_quadrotor_step_bounds_contain_sampled_steps(angle_centre, angle_width, rate_width):
    dyn = Quadrotor()
    centre = (3.0, 3.0, 5.0) + (angle_centre,) * 3 + (2.0,) * 3 + (rate_width,) * 3
    width = (0.5, 0.5, 0.5) + (angle_width,) * 3 + (1.0,) * 3 + (rate_width,) * 3
    s_lo, s_hi = _random_boxes(centre, width, 150, seed=11)
    u_lo, u_hi = _random_boxes((dyn.f_max / 2, 0.1, 0.1, 0.05), (dyn.f_max, 0.2, 0.2, 0.1), 150, 12)
    lo, hi = _check_containment(dyn, s_lo, s_hi, u_lo, u_hi, m=200)
    if angle_width < 1.0:  # small boxes give small, finite next boxes
        assert torch.isfinite(lo).all() and torch.isfinite(hi).all()


def test_quadrotor_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\[B, 12\]"):
        Quadrotor().step(torch.zeros(2, 11), torch.zeros(2, 4))


# ---- rotations -----------------------------------------------------------------------------------
def _rotation_from_quaternion(q):
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], dim=-1
    )  # third column of R(q)


def test_quaternion_is_unit_and_matches_rotation_matrix():
    g = torch.Generator().manual_seed(5)
    euler = (torch.rand(500, 3, generator=g, dtype=F64) * 2 - 1) * torch.tensor([3.0, 1.5, 3.0])
    q = quaternion_from_euler(euler)
    assert torch.allclose(q.norm(dim=-1), torch.ones(500, dtype=F64))
    assert torch.allclose(_rotation_from_quaternion(q), thrust_direction(euler), atol=1e-12)
    level = quaternion_from_euler(torch.zeros(1, 3, dtype=F64))
    assert torch.equal(level, torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64))
    yaw90 = quaternion_from_euler(torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=F64))
    assert torch.allclose(yaw90, torch.tensor([[math.sqrt(0.5), 0, 0, math.sqrt(0.5)]], dtype=F64))


@pytest.mark.parametrize("width", [1e-6, 0.1, 1.0, 4.0, 8.0])
def test_quaternion_bounds_contain_sampled_quaternions(width):
    lo, hi = _random_boxes((3.0, 1.5, 3.0), (width,) * 3, 200, seed=21)
    qlo, qhi = quaternion_from_euler_bounds(lo, hi)
    pts = _sample_in(lo, hi, 300, seed=22)
    q = quaternion_from_euler(pts.flatten(0, 1)).view(300, 200, 4)
    assert ((q >= qlo) & (q <= qhi)).all()
    if width <= 0.1:
        assert (qhi - qlo).max() < 0.3
