"""State-box splitting: the pieces cover the box, split reach contains sampled closed loops,
agrees with falsification, is tighter where CROWN is loose, and checks its options."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.verify.falsify import check_disjoint, falsify
from spvt_rl.verify.reach import reach
from spvt_rl.verify.split import check_split, merge_pieces, piece_counts, split_boxes
from tests.verify.conftest import make_toy_models
from tests.verify.test_coupled_step import (
    CoupledToyLaneTask,
    _assert_inside,
    corrective_models,
)
from tests.verify.test_reach import _initial_boxes, _sample_trajectories

F64 = torch.float64


def test_pieces_cover_the_box_and_respect_the_widths_and_the_cap():
    gen = torch.Generator().manual_seed(0)
    lo = torch.rand(40, 3, generator=gen, dtype=F64) - 0.5
    hi = lo + torch.rand(40, 3, generator=gen, dtype=F64) * torch.tensor(
        [0.3, 0.05, 2.0], dtype=F64
    )
    hi[:5] = lo[:5]  # points stay one piece
    widths = check_split([0.1, 0.01, None], 3, max_pieces=24)
    counts = piece_counts(lo, hi, widths, 24)
    assert (counts.prod(dim=1) <= 24).all() and (counts >= 1).all()
    assert (counts[:, 2] == 1).all() and (counts[:5] == 1).all()
    small = counts.prod(dim=1) < 24  # grids under the cap reach the asked widths
    assert ((hi - lo)[small, :2] / counts[small, :2] <= widths[:2] + 1e-12).all()
    p_lo, p_hi, owner = split_boxes(lo, hi, widths, 24)
    assert torch.equal(torch.bincount(owner, minlength=40), counts.prod(dim=1))
    assert (p_lo <= p_hi).all()
    # the hull of each box's pieces is the box itself, exactly
    h_lo, h_hi = merge_pieces(p_lo, p_hi, owner, 40)
    assert torch.equal(h_lo, lo) and torch.equal(h_hi, hi)
    # every sampled point of a box lies in one of its pieces
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(40, 200, 3, generator=gen, dtype=F64)
    for i in range(40):
        mine = owner == i
        inside = (x[i][:, None] >= p_lo[mine]) & (x[i][:, None] <= p_hi[mine])
        assert inside.all(dim=2).any(dim=1).all(), f"box {i}: a point is in no piece"


def test_merge_keeps_non_finite_bounds():
    lo = torch.tensor([[0.0, math.nan], [1.0, 2.0]])
    out_lo, out_hi = merge_pieces(lo, lo + 1, torch.tensor([0, 0]), 1)
    assert torch.isnan(out_lo[0, 1]) and torch.isnan(out_hi[0, 1])


@pytest.mark.parametrize(
    "widths, pieces, message",
    [
        ([0.1], 8, "one entry per state variable"),
        ([0.1, -1.0], 8, "positive"),
        ([0.1, 0.0], 8, "positive"),
        ([0.1, 0.1], 0, "max_pieces"),
    ],
)
def test_bad_split_options_raise_clear_errors(widths, pieces, message):
    with pytest.raises(ValueError, match=message):
        check_split(widths, 2, pieces)


def test_no_cut_at_all_means_no_splitting():
    assert check_split(None, 2, 8) is None
    assert check_split([None, None], 2, 8) is None


@pytest.fixture
def task() -> CoupledToyLaneTask:
    return CoupledToyLaneTask()


@pytest.mark.parametrize("models", ["corrective", "random"])
@pytest.mark.parametrize("method", ["ibp", "crown", "alpha-crown"])
@pytest.mark.parametrize("coupled", [True, False])
def test_sampled_closed_loops_stay_inside_split_boxes(task, method, models, coupled):
    gen, ctrl = corrective_models() if models == "corrective" else make_toy_models()
    lo, hi = _initial_boxes(task, 16, seed=21, radius=[0.03, 0.01])
    lo[:4] = hi[:4] = (lo[:4] + hi[:4]) / 2
    K = 8
    res = reach(
        gen, ctrl, task, lo, hi, K, method, coupled=coupled, split_widths=[0.01, 0.002],
        max_pieces=12,
    )  # fmt: skip
    assert res.propagated[1:].any()
    states, outputs = _sample_trajectories(gen, ctrl, task, lo, hi, K, m=64, seed=22)
    _assert_inside(res, states, outputs)


def test_split_boxes_are_tighter_than_one_pass(task):
    # the heading box is where the controller acts (d' = d + v dt sin psi has no action)
    gen, ctrl = corrective_models()
    lo, hi = _initial_boxes(task, 24, seed=23, radius=[0.05, 0.02])
    K = 6
    whole = reach(gen, ctrl, task, lo, hi, K, "crown")
    split = reach(gen, ctrl, task, lo, hi, K, "crown", split_widths=[0.01, 0.004], max_pieces=32)
    both = whole.propagated[K] & split.propagated[K]
    assert both.any()
    w_whole = (whole.upper[K] - whole.lower[K])[both, 1].sum()
    w_split = (split.upper[K] - split.lower[K])[both, 1].sum()
    assert w_split < 0.8 * w_whole
    assert split.verified_steps.sum() >= whole.verified_steps.sum()


def test_no_split_verified_state_is_falsified(task):
    gen, ctrl = corrective_models()
    s0, _ = _initial_boxes(task, 48, seed=24, radius=[0.0, 0.0])
    s0[:16, 0] = s0[:16, 0].sign() * 0.75  # near the lane edge
    K = 20
    res = reach(gen, ctrl, task, s0, s0, K, "crown", split_widths=[0.005, 0.002], max_pieces=16)
    fal = falsify(gen, ctrl, task, s0, K, samples=8, pgd_steps=8, seed=4)
    check_disjoint(res.verified_steps, fal.first_unsafe)
    assert (res.verified_steps == K).any()


@pytest.mark.reference
def test_authors_models_split_boxes_contain_sampled_closed_loops(carla_reference_dir):
    from spvt_rl.tasks.carla_ref import CarlaReferenceTask

    task = CarlaReferenceTask(carla_reference_dir)
    gen = task.pretrained_generator().to(F64)
    ctrl = task.pretrained_anchor().to(F64)
    s0 = task.sample_initial_states(8, torch.Generator().manual_seed(7)).to(F64)
    K = 4
    res = reach(gen, ctrl, task, s0, s0, K, "crown", split_widths=[None, 0.002], max_pieces=8)
    whole = reach(gen, ctrl, task, s0, s0, K, "crown")
    states, outputs = _sample_trajectories(gen, ctrl, task, s0, s0, K, m=128, seed=8)
    _assert_inside(res, states, outputs)
    width = (res.upper[K] - res.lower[K])[:, 1].sum()
    assert width < (whole.upper[K] - whole.lower[K])[:, 1].sum()
