"""float32 rows with a rounding budget: below the float64 rows on the same relaxations, close
to float64 end to end, and containing every sampled output, also on wide badly scaled nets."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from spvt_rl.bounds import BoundsError, compute_bounds
from spvt_rl.bounds.chain import ChainPath, find_chain
from spvt_rl.bounds.crown import Propagator, Settings
from spvt_rl.bounds.graph import build_graph
from tests.bounds.nets import assert_contains, build, random_boxes

CHAINS = ("relu_mlp", "leaky_mlp", "tanh_mlp", "sigmoid_mlp", "batchnorm_mlp", "two_input")
STRATEGIES = ("variables", "layers", "auto")


def _boxes(family, seed, n=6, radius=1.5):
    gen = torch.Generator().manual_seed(seed)
    net, shapes = build(family, gen)
    lows, highs = random_boxes(shapes, n, gen, max_radius=radius)
    lo = lows[0] if len(lows) == 1 else tuple(lows)
    hi = highs[0] if len(highs) == 1 else tuple(highs)
    return net.double(), lo, hi


@pytest.mark.parametrize("family", CHAINS)
@pytest.mark.parametrize("strategy", STRATEGIES)
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_float32_rows_are_lower_than_float64_rows_with_the_same_relaxations(family, strategy, seed):
    """The budget covers float32's rounding: on one set of intermediate bounds (so one set
    of relaxations), every float32 row bound lies below the float64 one, and close to it."""
    net, lo, hi = _boxes(family, seed)
    lows, highs = (lo, hi) if isinstance(lo, tuple) else ((lo,), (hi,))
    centres = [(a + b) / 2 for a, b in zip(lows, highs)]
    graph = build_graph(net, centres, torch.float64, False)
    prop = Propagator(graph, list(zip(lows, highs)), Settings("crown", "crown", intersect=False))
    prop._run()  # keeps the relaxations (run() frees them)
    chain = find_chain(graph)
    for node in chain.dense[1:]:
        idx = torch.arange(prop.ops[node].shape[0])[None, :]
        with torch.no_grad():
            ref = ChainPath(prop, chain, strategy=strategy).rows(node, idx)
            low = ChainPath(prop, chain, strategy=strategy, row_precision="float32").rows(node, idx)
        assert low.dtype == torch.float64
        assert bool((low <= ref).all()), float((low - ref).max())
        assert float((ref - low).max()) < 1e-3 * (1 + float(ref.abs().max()))


@pytest.mark.parametrize("family", CHAINS)
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_float32_rows_end_to_end_close_to_float64_and_contain_samples(family, seed):
    net, lo, hi = _boxes(family, seed)
    with torch.no_grad():
        lb64, ub64 = compute_bounds(net, lo, hi, "crown", intersect=False)
        lb32, ub32 = compute_bounds(net, lo, hi, "crown", intersect=False, row_precision="float32")
    assert lb32.dtype == torch.float64
    # a rounding budget, not a different method (relaxations move only by the budget); the
    # float32 budget is absolute (about 2^-24 x the sums of |terms|, ~1e-6 here), so the floor
    # keeps near-point outputs (seed 7638 of two_input: width 4e-14) from dividing by ~0
    width = (ub64 - lb64).clamp(min=1e-3)
    assert float(((lb64 - lb32).abs() / width).max()) < 1e-2
    assert float(((ub32 - ub64).abs() / width).max()) < 1e-2
    gen = torch.Generator().manual_seed(seed)
    lows, highs = (list(lo), list(hi)) if isinstance(lo, tuple) else ([lo], [hi])
    assert_contains(net, lows, highs, lb32, ub32, n=500, gen=gen)


def _wide_mlp(seed: int, width: int = 96, depth: int = 4, scale: float = 3.0) -> torch.nn.Module:
    """Wide, badly scaled layers: many unstable neurons and sums with heavy cancellation."""
    gen = torch.Generator().manual_seed(seed)
    layers: list[torch.nn.Module] = []
    dims = [6] + [width] * depth + [3]
    for i in range(len(dims) - 1):
        lin = torch.nn.Linear(dims[i], dims[i + 1]).double()
        with torch.no_grad():
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=gen, dtype=torch.float64))
            lin.weight.mul_(scale / dims[i] ** 0.5)
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=gen, dtype=torch.float64) * 5)
        layers += [lin, torch.nn.ReLU()]
    return torch.nn.Sequential(*layers[:-1]).eval()


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_rows_contain_samples_on_wide_badly_scaled_nets(strategy, seed):
    net = _wide_mlp(seed)
    gen = torch.Generator().manual_seed(seed)
    centre = torch.randn(20, 6, generator=gen, dtype=torch.float64) * 3
    radius = torch.rand(20, 6, generator=gen, dtype=torch.float64) * 2
    lo, hi = centre - radius, centre + radius
    kw = dict(intersect=True, intersect_intermediate=True, chain_strategy=strategy)
    lb32, ub32 = compute_bounds(net, lo, hi, "crown", row_precision="float32", **kw)
    assert_contains(net, [lo], [hi], lb32, ub32, n=2000, gen=gen)


def test_row_precision_is_checked():
    net, lo, hi = _boxes("relu_mlp", 0)
    with pytest.raises(BoundsError, match="row_precision"):
        compute_bounds(net, lo, hi, "crown", row_precision="float16")
    with pytest.raises(BoundsError, match="chain_strategy"):
        compute_bounds(net, lo, hi, "crown", chain_strategy="fastest")
