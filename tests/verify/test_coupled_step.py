"""Coupled step bounds (the heading update bounded with the steering it receives):
sampled containment, never looser than the interval step, falsification agreement."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks.coupling import HeadingCoupledStep
from spvt_rl.verify.falsify import FalsifySettings, check_disjoint, falsify
from spvt_rl.verify.reach import reach
from tests.verify.conftest import ToyLaneTask, make_toy_models
from tests.verify.test_reach import _initial_boxes, _sample_trajectories

F64 = torch.float64


class CoupledToyLaneTask(HeadingCoupledStep, ToyLaneTask):
    """The toy lane task with the bicycle tasks' coupled step."""


def corrective_models():
    """Steering that falls as psi rises: pixels tanh(d + 6 psi + 0.2 sum z), a = tanh(-2 mean):
    the coupled step shrinks the heading box where the interval step cannot."""
    gen = MLPGenerator(3, 2, (1, 4, 4), hidden=())
    ctrl = MLPController((1, 4, 4), 1, hidden=())
    with torch.no_grad():
        lin = gen.model[0]
        lin.weight.zero_()
        lin.weight[:, :3] = 0.2
        lin.weight[:, 3] = 1.0 / gen.condition_scale[0]
        lin.weight[:, 4] = 6.0 / gen.condition_scale[1]
        lin.bias.zero_()
        out = ctrl.network[0]
        out.weight.fill_(-2.0 / 16)
        out.bias.zero_()
    return gen.to(F64).eval(), ctrl.to(F64).eval()


def _assert_inside(result, states, outputs, tol=1e-12):
    """Every sampled state and action lies in its step's box (tol: lo + 1 * (hi - lo) may
    round past hi by an ulp)."""
    for t in range(result.horizon + 1):
        mask = result.propagated[t]
        lo, hi = result.lower[t][mask], result.upper[t][mask]
        x = states[t][:, mask]
        assert ((x >= lo - tol) & (x <= hi + tol)).all(), f"step {t}: a sampled state left its box"
    for t in range(result.horizon):
        mask = result.propagated[t + 1]
        a = outputs[t][:, mask]
        a_lo, a_hi = result.action_lower[t][mask], result.action_upper[t][mask]
        assert ((a >= a_lo - tol) & (a <= a_hi + tol)).all(), f"step {t}: an action left its box"


@pytest.fixture
def task() -> CoupledToyLaneTask:
    return CoupledToyLaneTask()


@pytest.mark.parametrize("models", ["corrective", "random"])
@pytest.mark.parametrize("method", ["ibp", "crown-ibp", "crown", "alpha-crown"])
def test_sampled_closed_loops_stay_inside_coupled_boxes(task, method, models):
    gen, ctrl = corrective_models() if models == "corrective" else make_toy_models()
    lo, hi = _initial_boxes(task, 16, seed=11, radius=[0.03, 0.01])
    lo[:4] = hi[:4] = (lo[:4] + hi[:4]) / 2
    K = 8
    res = reach(gen, ctrl, task, lo, hi, K, method)
    assert res.propagated[1:].any()
    states, outputs = _sample_trajectories(gen, ctrl, task, lo, hi, K, m=64, seed=12)
    _assert_inside(res, states, outputs)


def test_coupled_boxes_are_never_looser_and_tighter_for_a_corrective_controller(task):
    gen, ctrl = corrective_models()
    lo, hi = _initial_boxes(task, 32, seed=13, radius=[0.02, 0.01])
    K = 12
    coupled = reach(gen, ctrl, task, lo, hi, K, "crown")
    plain = reach(gen, ctrl, task, lo, hi, K, "crown", coupled=False)
    one = coupled.propagated[1] & plain.propagated[1]
    # one step from the same box: the coupled box lies inside the interval one
    assert (coupled.lower[1][one] >= plain.lower[1][one] - 1e-12).all()
    assert (coupled.upper[1][one] <= plain.upper[1][one] + 1e-12).all()
    both = coupled.propagated[-1] & plain.propagated[-1]
    w_coupled = (coupled.upper[-1, :, 1] - coupled.lower[-1, :, 1])[both]
    w_plain = (plain.upper[-1, :, 1] - plain.lower[-1, :, 1])[both]
    assert both.any() and (w_coupled < 0.5 * w_plain).all()
    assert (coupled.verified_steps >= plain.verified_steps).all()


def test_no_coupled_verified_state_is_falsified(task):
    gen, ctrl = corrective_models()
    s0, _ = _initial_boxes(task, 48, seed=14, radius=[0.0, 0.0])
    s0[:16, 0] = s0[:16, 0].sign() * 0.75  # near the lane edge
    K = 20
    res = reach(gen, ctrl, task, s0, s0, K, "crown")
    fal = falsify(gen, ctrl, task, s0, K, FalsifySettings(samples=8, pgd_steps=8), seed=3)
    check_disjoint(res.verified_steps, fal.first_unsafe)
    assert (res.verified_steps == K).any()


def test_tasks_without_a_coupling_step_with_the_action_box(toy_models):
    gen, ctrl = toy_models
    plain_task = ToyLaneTask()
    assert plain_task.step_coupling() is None
    s0 = torch.tensor([[0.1, 0.02], [-0.2, 0.0]], dtype=F64)
    a = reach(gen, ctrl, plain_task, s0, s0, 4, "crown")
    b = reach(gen, ctrl, plain_task, s0, s0, 4, "crown", coupled=False)
    assert torch.equal(a.upper, b.upper) and torch.equal(a.lower, b.lower)


@pytest.mark.reference
def test_authors_models_coupled_boxes_contain_sampled_closed_loops(carla_reference_dir):
    from spvt_rl.tasks.carla_ref import CarlaReferenceTask

    task = CarlaReferenceTask(carla_reference_dir)
    assert task.step_coupling() is not None
    gen = task.pretrained_generator().to(F64)
    ctrl = task.pretrained_anchor().to(F64)
    s0 = task.sample_initial_states(8, torch.Generator().manual_seed(5)).to(F64)
    K = 4
    res = reach(gen, ctrl, task, s0, s0, K, "crown")
    plain = reach(gen, ctrl, task, s0, s0, K, "crown", coupled=False)
    states, outputs = _sample_trajectories(gen, ctrl, task, s0, s0, K, m=128, seed=6)
    _assert_inside(res, states, outputs)
    assert (res.upper[1] <= plain.upper[1] + 1e-12).all()
