"""CROWN skips the output's backward pass where it cannot win: a monotone output activation
whose input has CROWN bounds at every neuron, intersected with IBP. The bound stays the one
the pass would give (up to rounding), it still contains sampled outputs, and it costs fewer
bounded rows."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds
from spvt_rl.bounds import crown as crown_module
from tests.bounds.nets import _randomize, assert_contains, mlp, random_boxes

D = torch.float64


def _net(act: type[nn.Module], seed: int, dims: list[int]) -> nn.Module:
    gen = torch.Generator().manual_seed(seed)
    net = nn.Sequential(mlp(dims), act())
    return _randomize(net, gen, scale=2.0).double()


def _forced_final(monkeypatch) -> None:
    monkeypatch.setattr(crown_module.Propagator, "_final_is_ibp", lambda self, out: False)


@pytest.mark.parametrize("act", [nn.Tanh, nn.Sigmoid, nn.ReLU])
@pytest.mark.parametrize("seed", range(4))
def test_skipped_output_pass_gives_the_same_bound(act, seed, monkeypatch):
    net = _net(act, seed, [3, 12, 12, 4])
    gen = torch.Generator().manual_seed(100 + seed)
    (lo,), (hi,) = random_boxes([(3,)], 16, gen, max_radius=1.5)
    with torch.no_grad():
        fast = compute_bounds(net, lo, hi, "crown")
        with monkeypatch.context() as m:
            _forced_final(m)
            slow = compute_bounds(net, lo, hi, "crown")
    scale = 1e-9 * (1 + slow[1].abs().max())
    assert torch.allclose(fast[0], slow[0], rtol=0, atol=float(scale))
    assert torch.allclose(fast[1], slow[1], rtol=0, atol=float(scale))
    assert_contains(net, [lo], [hi], *fast, n=200, gen=gen)


def test_output_pass_is_kept_where_it_can_win(monkeypatch):
    """Raw CROWN (intersect off) and capped intermediate bounds keep the output's own pass."""
    net = _net(nn.Tanh, 0, [3, 12, 12, 4])
    lo = -torch.ones(8, 3, dtype=D)
    hi = torch.ones(8, 3, dtype=D)
    calls = []
    original = crown_module.Propagator.final_bounds

    def counting(self, out, n):
        calls.append(n)
        return original(self, out, n)

    monkeypatch.setattr(crown_module.Propagator, "final_bounds", counting)
    compute_bounds(net, lo, hi, "crown")
    assert calls == []  # skipped: tanh of the CROWN bounds of its input
    compute_bounds(net, lo, hi, "crown", intersect=False)
    compute_bounds(net, lo, hi, "crown", crown_max_neurons=2)  # the output's input keeps IBP
    compute_bounds(net, lo, hi, "crown", intersect_intermediate=False)
    assert calls == [4, 4, 4]
