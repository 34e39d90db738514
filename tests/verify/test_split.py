"""State-box splitting: the pieces cover the box, regridding a union of pieces loses none of it,
split reach keeps sampled closed loops inside the union of its pieces, agrees with
falsification, is tighter where CROWN is loose, and checks its options."""

from __future__ import annotations

import math

import pytest
import torch

from spvt_rl.verify.dynamics_only import dynamics_only_reach
from spvt_rl.verify.falsify import FalsifySettings, check_disjoint, falsify
from spvt_rl.verify.reach import reach
from spvt_rl.verify.split import check_split, merge_pieces, piece_counts, regrid, split_boxes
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


def _in_some_piece(x: torch.Tensor, owner_of_x: torch.Tensor, pieces, tol: float = 0.0):
    """Bool [M]: point x[m] ([M, n]) lies in a piece (lo, hi, owner) of its own owner."""
    lo, hi, owner = pieces
    inside = (x[:, None] >= lo[None] - tol) & (x[:, None] <= hi[None] + tol)
    same = owner_of_x[:, None] == owner[None]
    return (inside.all(dim=2) & same).any(dim=1)


def test_regrid_covers_the_union_of_pieces_with_at_most_max_pieces_cells():
    gen = torch.Generator().manual_seed(3)
    n_owners, per = 30, 7
    owner = torch.arange(n_owners).repeat_interleave(per) * 3 + 5  # sparse, unsorted below
    centre = torch.randn(n_owners, 1, 3, generator=gen, dtype=F64)
    lo = (centre + 0.2 * torch.randn(n_owners, per, 3, generator=gen, dtype=F64)).reshape(-1, 3)
    hi = lo + torch.rand(n_owners * per, 3, generator=gen, dtype=F64) * torch.tensor(
        [0.1, 0.02, 0.3], dtype=F64
    )
    perm = torch.randperm(owner.numel(), generator=gen)
    lo, hi, owner = lo[perm], hi[perm], owner[perm]
    widths = check_split([0.05, 0.01, None], 3, max_pieces=10)
    c_lo, c_hi, c_owner = regrid(lo, hi, owner, widths, 10)
    assert set(c_owner.tolist()) == set(owner.tolist())
    assert (torch.bincount(c_owner) <= 10).all() and (c_lo <= c_hi).all()
    h_lo, h_hi = merge_pieces(lo, hi, owner, int(owner.max()) + 1)
    assert (c_lo >= h_lo[c_owner]).all() and (c_hi <= h_hi[c_owner]).all()
    # every sampled point of every piece (faces and corners included) lies in a cell
    t = torch.rand(owner.numel(), 40, 3, generator=gen, dtype=F64)
    t[:, :10] = t[:, :10].round()
    x = (lo[:, None] + t * (hi - lo)[:, None]).reshape(-1, 3)
    assert _in_some_piece(x, owner.repeat_interleave(40), (c_lo, c_hi, c_owner)).all()
    # tighter than cutting the hull: the cells leave out the space between the pieces
    g_lo, g_hi, _ = split_boxes(h_lo[owner.unique()], h_hi[owner.unique()], widths, 10)
    assert (c_hi - c_lo).prod(dim=1).sum() < 0.9 * (g_hi - g_lo).prod(dim=1).sum()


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
    _assert_inside_pieces(res, states)


def _assert_inside_pieces(res, states, tol=1e-12, every_step=True):
    """Every sampled state lies in one of its sample's pieces at every computed step
    (`every_step=False`: the early stops may end the log once no sample is bounded)."""
    assert res.pieces is not None
    assert len(res.pieces) == res.horizon + 1 if every_step else len(res.pieces) >= 2
    m, batch = states.shape[1], states.shape[2]
    for t, pieces in enumerate(res.pieces):
        computed = torch.unique(pieces[2])
        x = states[t][:, computed].reshape(-1, states.shape[-1])
        who = computed.repeat(m)
        assert _in_some_piece(x, who, pieces, tol).all(), f"step {t}: a state left every piece"
        assert computed.numel() <= batch


def _whole_and_split(task, K: int):
    """The corrective models' reach from wide boxes, one pass per step and split."""
    gen, ctrl = corrective_models()
    lo, hi = _initial_boxes(task, 24, seed=23, radius=[0.05, 0.02])
    whole = reach(gen, ctrl, task, lo, hi, K, "crown")
    split = reach(gen, ctrl, task, lo, hi, K, "crown", split_widths=[0.01, 0.004], max_pieces=32)
    return whole, split


def test_split_boxes_are_tighter_than_one_pass(task):
    # the heading box is where the controller acts (d' = d + v dt sin psi has no action)
    K = 6
    whole, split = _whole_and_split(task, K)
    both = whole.propagated[K] & split.propagated[K]
    assert both.any()
    w_whole = (whole.upper[K] - whole.lower[K])[both, 1].sum()
    w_split = (split.upper[K] - split.lower[K])[both, 1].sum()
    assert w_split < 0.8 * w_whole
    assert split.verified_steps.sum() >= whole.verified_steps.sum()


def test_boxes_bounded_counts_what_each_bound_pass_bounded(task):
    whole, split = _whole_and_split(task, 6)
    # one box per sample still bounded at step k (those whose step k + 1 was computed)
    assert torch.equal(whole.boxes_bounded, whole.propagated[1:].sum(1))
    # with splitting each of them is cut into 1 to max_pieces pieces, step 0 as split_boxes
    live = split.propagated[1:].sum(1)
    assert (split.boxes_bounded >= live).all() and (split.boxes_bounded <= 32 * live).all()
    assert split.boxes_bounded[0] == split.pieces[0][2].numel() > live[0]
    assert split.boxes_bounded.sum() > whole.boxes_bounded.sum()


def test_union_of_pieces_is_tighter_than_their_hull(task):
    """Carrying the pieces keeps how d and psi move together: after some steps the cover of
    their union is smaller than their hull (containment of both is tested above)."""
    gen, ctrl = corrective_models()
    lo, hi = _initial_boxes(task, 24, seed=23, radius=[0.0, 0.02])
    K = 4
    res = reach(gen, ctrl, task, lo, hi, K, "crown", split_widths=[None, 0.002], max_pieces=16)
    # the cells of the next step's grid do not overlap: their areas add up to the union's cover
    widths = check_split([None, 0.002], 2, 16)
    c_lo, c_hi, owner = regrid(*res.pieces[K], widths, 16)
    area = torch.zeros(24, dtype=F64).index_add(0, owner, (c_hi - c_lo).prod(dim=1))
    hull = (res.upper[K] - res.lower[K]).prod(dim=1)
    done = res.propagated[K]
    assert (area[done] <= hull[done] * (1 + 1e-9)).all()
    assert area[done].sum() < 0.9 * hull[done].sum()


def test_dynamics_only_union_contains_any_action_trajectories(task):
    lo, hi = _initial_boxes(task, 12, seed=31, radius=[0.02, 0.01])
    K = 6
    dyn = dynamics_only_reach(task, lo, hi, K, split_widths=[0.01, 0.002], max_pieces=12)
    whole = dynamics_only_reach(task, lo, hi, K)
    g = torch.Generator().manual_seed(32)
    s = lo + torch.rand(256, *lo.shape, generator=g, dtype=F64) * (hi - lo)
    for t in range(1, K + 1):
        a = torch.rand(256, 12, 1, generator=g, dtype=F64) * 2 - 1
        a[:64] = a[:64].sign()
        s = task.step(s.reshape(-1, 2), a.reshape(-1, 1)).view(256, 12, 2)
        live = dyn.verified_steps >= t - 1
        assert (
            (s[:, live] >= dyn.lower[t][live] - 1e-12) & (s[:, live] <= dyn.upper[t][live] + 1e-12)
        ).all()
    assert (dyn.verified_steps >= whole.verified_steps).all()


def test_no_split_verified_state_is_falsified(task):
    gen, ctrl = corrective_models()
    s0, _ = _initial_boxes(task, 48, seed=24, radius=[0.0, 0.0])
    s0[:16, 0] = s0[:16, 0].sign() * 0.75  # near the lane edge
    K = 20
    res = reach(gen, ctrl, task, s0, s0, K, "crown", split_widths=[0.005, 0.002], max_pieces=16)
    fal = falsify(gen, ctrl, task, s0, K, FalsifySettings(samples=8, pgd_steps=8), seed=4)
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


def test_split_reach_when_the_dynamics_decide_every_state_first(toy_task, toy_models):
    """With the early stop and splitting, a batch whose every state the dynamics decide before
    any bound pass has no pieces to cut: each state counts K (found by the fuzzer: the empty
    piece list used to fail in split_boxes)."""
    gen, ctrl = toy_models
    s = torch.tensor([[0.0, 0.0], [0.05, -0.01]], dtype=F64)  # near the centre, K = 2
    res = reach(gen, ctrl, toy_task, s, s, 2, "crown", split_widths=[0.05, 0.004],
                max_pieces=8, stop_when_decided=True)  # fmt: skip
    assert res.verified_steps.tolist() == [2, 2]
    assert not bool(res.propagated[1:].any())
    lo, hi, owner = split_boxes(s[:0], s[:0], torch.tensor([0.05, 0.004], dtype=F64), 8)
    assert lo.shape == hi.shape == (0, 2) and owner.numel() == 0


def test_split_reach_pools_the_pieces_the_dynamics_decide(task):
    """With splitting and `stop_when_decided`, a piece whose dynamics-only reach stays safe to
    step K is stepped by the interval step from then on instead of bounded (its sample's
    action box is then the whole range): every sampled closed loop stays inside the union of
    the pieces, no verified state is falsified, and a state the full split reach verifies to
    K still counts K."""
    gen, ctrl = corrective_models()
    lo, hi = _initial_boxes(task, 32, seed=25, radius=[0.02, 0.005])
    lo[:8, 0] = lo[:8, 0].sign() * 0.7  # some near the lane edge
    hi[:8, 0] = lo[:8, 0] + 0.02
    K = 16
    opts = {"split_widths": [0.01, 0.002], "max_pieces": 12}
    full = reach(gen, ctrl, task, lo, hi, K, "crown", **opts)
    fast = reach(gen, ctrl, task, lo, hi, K, "crown", stop_when_decided=True, **opts)
    both = full.propagated[1:] & fast.propagated[1:]
    whole = (fast.action_lower <= -1) & (fast.action_upper >= 1)
    narrower = (full.action_upper - full.action_lower) < 2 - 1e-6
    assert (both & (whole & narrower).all(dim=2)).any(), "no piece was pooled"
    states, outputs = _sample_trajectories(gen, ctrl, task, lo, hi, K, m=64, seed=26)
    _assert_inside(fast, states, outputs)
    _assert_inside_pieces(fast, states, every_step=False)
    fal = falsify(gen, ctrl, task, lo, K, FalsifySettings(samples=8, pgd_steps=8), seed=27)
    check_disjoint(fast.verified_steps, fal.first_unsafe)
    assert (fast.verified_steps[full.verified_steps == K] == K).all()
    assert (fast.verified_steps >= 0).all()
