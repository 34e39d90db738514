"""The generic backward pass's cheaper arithmetic: the one-pass relaxation product and the
CPU's cache-sized row chunks give the bounds the plain formulas give, and they still contain
sampled outputs of every op family."""

from __future__ import annotations

import pytest
import torch

from spvt_rl.bounds import compute_bounds
from spvt_rl.bounds import crown as crown_module
from spvt_rl.bounds.ops.activation import Relaxation
from spvt_rl.bounds.ops.base import flat_sum
from tests.bounds.nets import FAMILIES, assert_contains, build, random_boxes


def _reference(A: torch.Tensor, rel: Relaxation) -> tuple[torch.Tensor, torch.Tensor | int]:
    """CROWN's relaxation step written out: positive parts take the lower line."""
    pos, neg = A.clamp(min=0), A.clamp(max=0)
    A_new = pos * rel.lw + neg * rel.uw
    bias = 0
    if rel.lb is not None:
        bias = bias + flat_sum(pos * rel.lb)
    if rel.ub is not None:
        bias = bias + flat_sum(neg * rel.ub)
    return A_new, bias


@pytest.mark.parametrize("intercepts", ["none", "lower", "upper", "both"])
@pytest.mark.parametrize("rel_batch", ["per_sample", "shared", "per_row"])
def test_relaxation_step_matches_the_written_out_formula(intercepts, rel_batch):
    gen = torch.Generator().manual_seed(3)
    B, R, shape = 5, 3, (2, 4, 4)
    A = torch.randn(B, R, *shape, generator=gen, dtype=torch.float64)
    A[:, 0] = 0.0  # zero coefficients take either line
    lead = {"per_sample": (B, 1), "shared": (1, 1), "per_row": (B, R)}[rel_batch]

    def t() -> torch.Tensor:
        return torch.randn(*lead, *shape, generator=gen, dtype=torch.float64)

    rel = Relaxation(
        t(),
        t() if intercepts in ("lower", "both") else None,
        t(),
        t() if intercepts in ("upper", "both") else None,
    )
    A_new, bias = crown_module._apply_relaxation(A, rel)
    ref_A, ref_bias = _reference(A, rel)
    assert torch.equal(A_new, ref_A)  # one of the two products is exactly 0
    if intercepts == "none":
        assert isinstance(bias, int) and bias == 0
    else:
        assert bias.shape == (B, R)
        torch.testing.assert_close(bias, ref_bias, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("family", FAMILIES)
def test_one_row_per_pass_gives_the_same_bounds_and_contains(family, monkeypatch):
    gen = torch.Generator().manual_seed(11)
    net, shapes = build(family, gen)
    boxes = random_boxes(shapes, 6, gen, max_radius=0.8)
    box = tuple(tuple(b) for b in boxes)
    with torch.no_grad():
        wide = compute_bounds(net, *box, "crown")
        with monkeypatch.context() as m:
            m.setattr(crown_module, "CPU_PASS_BYTES", 1)  # every pass takes a single neuron
            narrow = compute_bounds(net, *box, "crown")
    scale = 1e-9 * (1 + wide[1].abs().max())
    assert torch.allclose(narrow[0], wide[0], atol=float(scale), rtol=0)
    assert torch.allclose(narrow[1], wide[1], atol=float(scale), rtol=0)
    assert_contains(net, *boxes, *narrow, 200, gen)


def test_cpu_pass_chunks_follow_the_byte_cap(monkeypatch):
    """With the cap at a few rows' worth, the generic pass splits its rows into more passes."""
    gen = torch.Generator().manual_seed(5)
    net, shapes = build("conv_transpose", gen)
    lows, highs = random_boxes(shapes, 4, gen, max_radius=0.5)
    calls = []
    backward = crown_module.Propagator.backward

    def counting(self, start, idx, *args, **kwargs):
        calls.append(idx.shape[1])
        return backward(self, start, idx, *args, **kwargs)

    monkeypatch.setattr(crown_module.Propagator, "backward", counting)
    with torch.no_grad():
        compute_bounds(net, tuple(lows), tuple(highs), "crown")
        wide_calls = list(calls)
        calls.clear()
        monkeypatch.setattr(crown_module, "CPU_PASS_BYTES", 1)
        compute_bounds(net, tuple(lows), tuple(highs), "crown")
    assert max(calls) == 1
    assert sum(calls) == sum(wide_calls)  # the same rows, in more passes
    assert len(calls) > len(wide_calls)
