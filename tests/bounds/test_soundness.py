"""Soundness: on random networks of every op family and random boxes, no sampled output (corners
included) falls outside the bounds of any method; and the tightness order holds per output."""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spvt_rl.bounds import compute_bounds
from tests.bounds.nets import FAMILIES, assert_contains, build, random_boxes

METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")
# (method, options): IBP has nothing to intersect with; CROWN-IBP has no CROWN intermediates.
FINAL, RAW, TIGHT = {}, {"intersect": False}, {"intersect_intermediate": True}
RUNS = [("ibp", FINAL)] + [("crown", o) for o in (FINAL, RAW, TIGHT)]
RUNS += [("crown-ibp", o) for o in (FINAL, RAW)] + [("alpha-crown", o) for o in (RAW, TIGHT)]
FAST = dict(alpha_iterations=5)


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), radius=st.sampled_from([0.05, 0.5, 2.0]))
def test_every_method_contains_sampled_outputs(family, seed, radius):
    gen = torch.Generator().manual_seed(seed)
    net, shapes = build(family, gen)
    lows, highs = random_boxes(shapes, 3, gen, max_radius=radius)
    lo_arg = lows[0] if len(lows) == 1 else tuple(lows)
    hi_arg = highs[0] if len(highs) == 1 else tuple(highs)
    for method, options in RUNS:
        lb, ub = compute_bounds(net, lo_arg, hi_arg, method, **options, **FAST)
        assert lb.shape == ub.shape
        assert bool((lb <= ub + 1e-12 * (1 + ub.abs())).all())
        assert_contains(net, lows, highs, lb, ub, n=700, gen=gen)


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_tightness_order_per_output(family, seed):
    gen = torch.Generator().manual_seed(seed)
    net, shapes = build(family, gen)
    lows, highs = random_boxes(shapes, 4, gen, max_radius=0.7)
    lo_arg = lows[0] if len(lows) == 1 else tuple(lows)
    hi_arg = highs[0] if len(highs) == 1 else tuple(highs)
    tol = 1e-9
    for tight in (False, True):
        width = {}
        for method in METHODS:
            lb, ub = compute_bounds(
                net, lo_arg, hi_arg, method, intersect_intermediate=tight, **FAST
            )
            width[method] = ub - lb
        assert bool((width["alpha-crown"] <= width["crown"] + tol).all())
        assert bool((width["crown"] <= width["ibp"] + tol).all())
        assert bool((width["crown-ibp"] <= width["ibp"] + tol).all())


def test_float32_bounds_contain_outputs():
    gen = torch.Generator().manual_seed(3)
    net, shapes = build("residual", gen)
    net = net.float()
    lows, highs = random_boxes(shapes, 4, gen)
    lows, highs = [t.float() for t in lows], [t.float() for t in highs]
    for method in METHODS:
        lb, ub = compute_bounds(net, lows[0], highs[0], method, **FAST)
        assert lb.dtype == torch.float32
        assert_contains(net, lows, highs, lb, ub, n=1000, gen=gen, tol=1e-5)
