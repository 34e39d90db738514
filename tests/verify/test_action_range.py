"""Controller outputs outside the task's action range (issue 13, item 3).

The coupled heading step evaluates tan(phi) - phi at the ends of the steering box, which is only
valid while the box stays inside (-pi/2, pi/2); and `reach` must refuse a controller whose
output is not bounded to [-1, 1] instead of certifying it silently.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.objectives.safety import SafetyLoss
from spvt_rl.tasks.lane import LaneTask
from spvt_rl.tasks.minicity import MiniCityTask
from spvt_rl.tasks.taxi import TaxiTask
from spvt_rl.verify.reach import (
    check_controller_output,
    controller_output_range,
    next_box,
    reach,
    step_inputs,
)
from tests.verify.test_coupled_step import CoupledToyLaneTask

F64 = torch.float64


def _true_heading(task, psi: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """psi' of the concrete step for every (psi, a) pair (d = 0, context zero)."""
    s = torch.zeros(psi.numel(), task.state_dim, dtype=F64)
    s[:, 1] = psi
    if isinstance(task, LaneTask):
        s[:, 2] = 1.0  # town one-hot
    return task.step(s, a[:, None])[:, 1]


@pytest.mark.parametrize("make", [CoupledToyLaneTask, TaxiTask, LaneTask, MiniCityTask])
@pytest.mark.parametrize("a_box", [(2.0, 4.0), (-4.0, -2.0), (3.5, 4.0), (1.05, 1.2)])
def test_coupled_step_contains_the_true_heading_for_actions_outside_minus_one_one(make, a_box):
    """The issue's example: an action box [2, 4] took tan(phi) - phi at its ends across the
    asymptote (psi' in a box of width 0.5 where the truth reaches 1e15); now every row whose
    steering leaves (-pi/2, pi/2) gets the plain interval step, which is sound there."""
    task = make()
    psi_lo, psi_hi = -0.02, 0.03
    lo = torch.zeros(1, task.state_dim, dtype=F64)
    hi = torch.zeros(1, task.state_dim, dtype=F64)
    lo[0, 1], hi[0, 1] = psi_lo, psi_hi
    if isinstance(task, LaneTask):
        lo[0, 2] = hi[0, 2] = 1.0
    a_lo = torch.tensor([[a_box[0]]], dtype=F64)
    a_hi = torch.tensor([[a_box[1]]], dtype=F64)
    k = task.dynamics.turn_gain * task.max_steer
    y_lo, y_hi = a_lo + psi_lo / k, a_hi + psi_hi / k  # exact range of a + psi / k
    n_lo, n_hi = task.coupled_step_bounds(lo, hi, a_lo, a_hi, y_lo, y_hi)
    # a dense grid of steering values, plus the ones closest to tan's asymptotes
    a = torch.linspace(a_box[0], a_box[1], 20001, dtype=F64)
    poles = torch.tensor([0.5 * math.pi, -0.5 * math.pi], dtype=F64) / task.max_steer
    poles = poles[(poles > a_box[0]) & (poles < a_box[1])]
    near = torch.cat([poles - 1e-9, poles + 1e-9, poles - 1e-12, poles + 1e-12])
    a = torch.cat([a, near])
    for psi in (psi_lo, psi_hi, 0.0):
        true = _true_heading(task, torch.full_like(a, psi), a)
        assert bool((true >= n_lo[0, 1]).all() & (true <= n_hi[0, 1]).all()), (
            f"psi' in [{true.min().item():.4g}, {true.max().item():.4g}] left the coupled box "
            f"[{n_lo[0, 1].item():.4g}, {n_hi[0, 1].item():.4g}]"
        )
    plain_lo, plain_hi = task.step_bounds(lo, hi, a_lo, a_hi)
    assert n_lo[0, 1] >= plain_lo[0, 1] and n_hi[0, 1] <= plain_hi[0, 1]  # never looser


def test_coupled_step_keeps_its_tightening_inside_the_branch():
    """Inside (-pi/2, pi/2) the coupled step still narrows the heading (here with a box past
    [-1, 1]: phi up to 0.63 rad, still on tan's middle branch)."""
    task = CoupledToyLaneTask()
    lo = torch.tensor([[0.0, -0.05]], dtype=F64)
    hi = torch.tensor([[0.0, 0.05]], dtype=F64)
    a_lo, a_hi = torch.tensor([[0.9]], dtype=F64), torch.tensor([[1.2]], dtype=F64)
    k = task.dynamics.turn_gain * task.max_steer
    # a corrective controller: a + psi / k varies far less than a and psi / k apart
    y_lo, y_hi = torch.tensor([[1.0]], dtype=F64), torch.tensor([[1.0 + 0.01 / k]], dtype=F64)
    n_lo, n_hi = task.coupled_step_bounds(lo, hi, a_lo, a_hi, y_lo, y_hi)
    p_lo, p_hi = task.step_bounds(lo, hi, a_lo, a_hi)
    assert (n_hi - n_lo)[0, 1] < 0.5 * (p_hi - p_lo)[0, 1]


def unbounded_models():
    """The issue's controller: no final tanh, output 3 + 1.0 * tanh(mean pixel): a in [2, 4]."""
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=())
    ctrl = MLPController((1, 4, 4), 1, hidden=())
    ctrl.network[-1] = nn.Identity()  # drop the final Tanh
    with torch.no_grad():
        lin = gen.model[0]
        lin.weight.zero_()
        lin.weight[:, :3] = 1.0
        lin.weight[:, 4] = 6.0 / gen.condition_scale[1]
        lin.bias.zero_()
        out = ctrl.network[0]
        out.weight.fill_(1.0 / 16)
        out.bias.fill_(3.0)
    return gen.to(F64).eval(), ctrl.to(F64).eval()


def test_reach_refuses_a_controller_without_a_final_tanh():
    """Before: reach certified the [2, 4] controller through the wrong coupled step."""
    task = CoupledToyLaneTask()
    gen, ctrl = unbounded_models()
    s = torch.tensor([[0.1, 0.01]], dtype=F64)
    with pytest.raises(ValueError, match=r"MLPController.*not bounded.*\[-1, 1\].*Linear.*Tanh"):
        reach(gen, ctrl, task, s, s, 3, "crown")


def test_an_unbounded_action_box_still_gets_a_sound_step():
    """Below the check (step_inputs + next_box, the pieces SafetyLoss and reach share), a step
    with an action box past pi/2 is contained: the coupled step falls back to the interval one."""
    task = CoupledToyLaneTask()
    gen, ctrl = unbounded_models()
    s = torch.tensor([[0.1, 0.01], [0.0, -0.02]], dtype=F64)
    a_lo, a_hi, y_lo, y_hi = step_inputs(gen, ctrl, task, s, s, "crown")
    assert y_lo is not None and bool((a_hi * task.max_steer > 0.5 * math.pi).all())
    n_lo, n_hi = next_box(task, s, s, a_lo, a_hi, y_lo, y_hi)
    g = torch.Generator().manual_seed(0)
    z = task.sample_latent(4096, g, dtype=F64)
    z[:2048] = torch.sign(z[:2048]) * task.latent_bound
    for i in range(s.shape[0]):
        si = s[i : i + 1].expand(z.shape[0], -1)
        with torch.no_grad():
            nxt = task.step(si, ctrl(gen(z, task.condition(si))))
        assert bool(((nxt >= n_lo[i]) & (nxt <= n_hi[i])).all())


class _Functional(nn.Module):
    def __init__(self, ending: str) -> None:
        super().__init__()
        self.linear = nn.Linear(16, 1)
        self.ending = ending

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.linear(image.flatten(1))
        if self.ending == "tanh":
            return torch.tanh(x).view(-1, 1)
        if self.ending == "clamp":
            return x.clamp(-1.0, 1.0)
        if self.ending == "sigmoid":
            return torch.sigmoid(x)
        if self.ending == "scaled_tanh":
            return 2.0 * torch.tanh(x)
        return x


@pytest.mark.parametrize(
    ("controller", "accepted"),
    [
        (MLPController((1, 4, 4), 1, hidden=(8,)), True),
        (_Functional("tanh"), True),
        (_Functional("clamp"), True),
        (_Functional("sigmoid"), True),
        (nn.Sequential(nn.Flatten(), nn.Linear(16, 1), nn.Hardtanh(), nn.Flatten()), True),
        (nn.Sequential(nn.Flatten(), nn.Linear(16, 1), nn.Hardtanh(-2.0, 2.0)), False),
        (_Functional("scaled_tanh"), False),
        (_Functional("linear"), False),
        (nn.Sequential(nn.Flatten(), nn.Linear(16, 1)), False),
    ],
)
def test_the_output_check_reads_the_final_operation(controller, accepted):
    task = CoupledToyLaneTask()
    if accepted:
        check_controller_output(controller, task, "mine")
        low, high = controller_output_range(controller)[0]
        assert -1.0 <= low <= high <= 1.0
    else:
        with pytest.raises(ValueError, match=r"controller 'mine' .*action range \[-1, 1\]"):
            check_controller_output(controller, task, "mine")


def test_safety_loss_refuses_an_unbounded_controller():
    gen, ctrl = unbounded_models()
    with pytest.raises(ValueError, match="not bounded"):
        SafetyLoss(gen, ctrl, CoupledToyLaneTask(), horizon=2)


def test_plain_drone_step_contains_actions_outside_minus_one_one():
    """The quadrotor's interval step is affine in thrust and torques: sound for any action box,
    so the plain step needs no [-1, 1] assumption (only the coupled bicycle step did)."""
    from spvt_rl.tasks.drone import DroneTask

    task = DroneTask()
    g = torch.Generator().manual_seed(3)
    lo, hi = task.initial_state_bounds()
    lo, hi = lo[None].to(F64), hi[None].to(F64)
    a_lo = torch.full((1, 4), -3.0, dtype=F64)
    a_hi = torch.full((1, 4), 2.5, dtype=F64)
    n_lo, n_hi = task.step_bounds(lo, hi, a_lo, a_hi)
    t = torch.rand(4096, 12, generator=g, dtype=F64)
    t[:1024] = t[:1024].round()
    s = lo + t * (hi - lo)
    u = torch.rand(4096, 4, generator=g, dtype=F64)
    u[:1024] = u[:1024].round()
    a = a_lo + u * (a_hi - a_lo)
    nxt = task.step(s, a)
    assert bool(((nxt >= n_lo) & (nxt <= n_hi)).all())
