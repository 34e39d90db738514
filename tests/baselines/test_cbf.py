"""The SAC-RCBF safety layer: closed-form projection onto the CBF interval of the bicycle."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.tasks import make_task
from spvt_rl.tasks.cbf import PathFollowingCBF


def _task(name: str):
    return make_task(compose([f"task={name}"]).task)


@pytest.mark.parametrize("name", ["taxi", "lane", "minicity"])
def test_layer_keeps_adversarial_rollouts_safe(name):
    """Random and bang-bang actions through the layer never leave the lane from states inside
    the barrier's safe set, while the same actions without it do."""
    task = _task(name)
    cbf = PathFollowingCBF(task)
    g = torch.Generator().manual_seed(0)
    s = task.sample_initial_states(2000, g)
    s = s[cbf.barrier(s) >= 0]
    raw = s.clone()
    left_with, left_without = (
        torch.zeros(len(s), dtype=torch.bool),
        torch.zeros(len(s), dtype=torch.bool),
    )
    for _ in range(200):
        a = 2 * torch.rand(len(s), 1, generator=g) - 1
        a = torch.where(torch.rand(len(s), 1, generator=g) < 0.5, a.sign(), a)
        s = task.step(s, cbf(s, a))
        raw = task.step(raw, a)
        left_with |= ~task.is_safe(s)
        left_without |= ~task.is_safe(raw)
    assert not left_with.any()
    assert left_without.float().mean() > 0.3


def test_projection_is_idempotent_and_passes_gradients_inside():
    task = _task("lane")
    cbf = PathFollowingCBF(task)
    s = task.sample_initial_states(512, torch.Generator().manual_seed(1))
    a = (2 * torch.rand(512, 1) - 1).requires_grad_(True)
    safe = cbf(s, a)
    assert torch.equal(cbf(s, safe.detach()), safe.detach())
    lo, hi = cbf.interval(s)
    assert ((safe >= lo) & (safe <= hi)).all()
    safe.sum().backward()
    inside = (a.detach() > lo) & (a.detach() < hi)
    assert inside.any() and (~inside).any()
    assert torch.equal(a.grad, inside.float())  # identity inside the interval, clamped outside


def test_layer_refuses_tasks_it_cannot_model():
    with pytest.raises(ValueError, match="bicycle path-following task"):
        PathFollowingCBF(_task("drone"))
    with pytest.raises(ValueError, match="gamma"):
        PathFollowingCBF(_task("lane"), gamma=0.0)
    cbf = PathFollowingCBF(_task("lane"))
    with pytest.raises(ValueError, match="action"):
        cbf(torch.zeros(3, 6), torch.zeros(3, 2))
