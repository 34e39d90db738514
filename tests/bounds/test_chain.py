"""The dense-chain fast path computes exactly the generic backward CROWN bounds."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from spvt_rl.bounds import chain, compute_bounds
from spvt_rl.bounds.chain import find_chain
from spvt_rl.bounds.graph import build_graph
from tests.bounds.nets import build, random_boxes

CHAINS = ("relu_mlp", "leaky_mlp", "tanh_mlp", "sigmoid_mlp", "batchnorm_mlp", "two_input")


@pytest.mark.parametrize("family", CHAINS)
@pytest.mark.parametrize("strategy", ("auto", "variables", "layers"))
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_fast_path_equals_generic_pass(family, strategy, seed):
    _assert_fast_equals_generic(family, strategy, seed)


def _assert_fast_equals_generic(family: str, strategy: str, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    net, shapes = build(family, gen)
    lows, highs = random_boxes(shapes, 7, gen, max_radius=1.5)
    lo = lows[0] if len(lows) == 1 else tuple(lows)
    hi = highs[0] if len(highs) == 1 else tuple(highs)
    for method in ("crown", "crown-ibp"):
        for intersect, tight in ((True, False), (False, False), (True, True)):
            kw = dict(intersect=intersect, intersect_intermediate=tight, max_batch=5)
            fast = compute_bounds(net, lo, hi, method, chain_strategy=strategy, **kw)
            slow = compute_bounds(net, lo, hi, method, fast_path=False, **kw)
            assert torch.allclose(fast[0], slow[0], atol=1e-11, rtol=0)
            assert torch.allclose(fast[1], slow[1], atol=1e-11, rtol=0)


def test_chain_detection():
    gen = torch.Generator().manual_seed(0)
    for family in CHAINS:
        net, shapes = build(family, gen)
        centres = [torch.zeros(1, *s, dtype=torch.float64) for s in shapes]
        assert find_chain(build_graph(net, centres, torch.float64, False)) is not None, family
    for family in ("conv", "residual", "functional"):
        net, shapes = build(family, gen)
        centres = [torch.zeros(1, *s, dtype=torch.float64) for s in shapes]
        graph = build_graph(net, centres, torch.float64, False)
        assert find_chain(graph) is None, family


@pytest.mark.parametrize("share", (0, 10**9), ids=("gathered", "dense"))
@pytest.mark.parametrize("family", ("relu_mlp", "leaky_mlp", "batchnorm_mlp"))
@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_both_products_of_the_stable_part_equal_the_generic_pass(family, share, seed):
    """The stable neurons' product, per-sample gathered columns or one dense GEMM with the
    unstable columns scaled by 0, gives the generic pass's bounds either way."""
    previous = chain.DENSE_STABLE_SHARE
    chain.DENSE_STABLE_SHARE = share
    try:
        _assert_fast_equals_generic(family, "variables", seed)
    finally:
        chain.DENSE_STABLE_SHARE = previous
