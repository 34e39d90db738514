"""Generators: shapes, condition scaling, checkpoint round trip and boundability."""

from __future__ import annotations

import operator

import pytest
import torch
import torch.fx
from torch import nn

from spvt_rl.models.checkpoint import load_module, save_checkpoint
from spvt_rl.models.cnn_generator import CNNGenerator
from spvt_rl.models.generator import MLPGenerator

# The bound engine's op set (DESIGN.md): anything else in a generator's forward is a bug.


pytestmark = pytest.mark.usefixtures("one_torch_thread")


ALLOWED_MODULES = (
    nn.Linear,
    nn.Conv2d,
    nn.ConvTranspose2d,
    nn.BatchNorm1d,
    nn.BatchNorm2d,
    nn.ReLU,
    nn.LeakyReLU,
    nn.Tanh,
    nn.Sigmoid,
    nn.Identity,
    nn.Flatten,
)
ALLOWED_FUNCTIONS = {torch.cat, operator.add, operator.mul, operator.getitem, torch.flatten}
ALLOWED_METHODS = {"view", "reshape", "flatten", "unsqueeze"}


def _assert_boundable_ops(module: nn.Module) -> None:
    traced = torch.fx.symbolic_trace(module)
    submodules = dict(traced.named_modules())
    for node in traced.graph.nodes:
        if node.op == "call_module":
            assert isinstance(submodules[node.target], ALLOWED_MODULES), node.target
        elif node.op == "call_function":
            assert node.target in ALLOWED_FUNCTIONS, node.target
        elif node.op == "call_method":
            assert node.target in ALLOWED_METHODS, node.target


def _small_cnn() -> CNNGenerator:
    return CNNGenerator(4, 7, (1, 16, 16), embed_dim=16, base_channels=4, n_res_blocks=2)


def test_cnn_generator_shapes_and_range():
    g = CNNGenerator(10, 7)  # the paper's drone generator
    z = torch.rand(3, 10) * 2 - 1
    out = g(z, torch.randn(3, 7))
    assert out.shape == (3, 1, 64, 64)
    assert out.abs().max() <= 1.0
    assert g.start_shape == (96, 8, 8)
    assert sum(isinstance(m, nn.ConvTranspose2d) for m in g.modules()) == 3
    assert sum(m.__class__.__name__ == "ResidualBlock" for m in g.modules()) == 2


def test_cnn_generator_rejects_bad_sizes():
    with pytest.raises(ValueError, match="multiple"):
        CNNGenerator(10, 7, (1, 60, 64))
    with pytest.raises(ValueError, match="condition_scale"):
        CNNGenerator(10, 7, condition_scale=[1.0, 2.0])


def test_cnn_generator_uses_z_and_condition():
    g = _small_cnn().eval()
    z = torch.rand(2, 4)
    c = torch.randn(2, 7)
    base = g(z, c)
    assert (g(z + 0.5, c) - base).abs().max() > 1e-4
    assert (g(z, c + 0.5) - base).abs().max() > 1e-4


def test_generators_contain_only_boundable_ops():
    _assert_boundable_ops(MLPGenerator(10, 2, (1, 8, 16)))
    _assert_boundable_ops(_small_cnn())


def test_cnn_checkpoint_round_trip(tmp_path):
    g = _small_cnn().eval()
    arch = {
        "kind": "cnn_generator",
        "latent_dim": 4,
        "condition_dim": 7,
        "image_shape": [1, 16, 16],
        "embed_dim": 16,
        "base_channels": 4,
        "n_res_blocks": 2,
        "condition_scale": [0.5] * 7,
    }
    with torch.no_grad():
        g.condition_scale.fill_(0.5)
    path = save_checkpoint(tmp_path / "g.pt", g, arch)
    loaded = load_module(path)
    z, c = torch.rand(5, 4), torch.randn(5, 7)
    assert torch.equal(loaded(z, c), g(z, c))
    with pytest.raises(ValueError, match="does not match"):
        load_module(save_checkpoint(tmp_path / "bad.pt", g, {**arch, "base_channels": 8}))


def _bounds_engine():
    bounds = pytest.importorskip("spvt_rl.bounds", reason="bound engine not available yet")
    if not hasattr(bounds, "compute_bounds"):
        pytest.skip("bound engine not available yet")
    return bounds


@pytest.mark.parametrize("method", ["ibp", "crown"])
def test_generators_are_boundable_and_bounds_contain_samples(method):
    bounds = _bounds_engine()
    torch.manual_seed(0)
    for g in (MLPGenerator(4, 2, (1, 8, 16), hidden=(32, 32)), _small_cnn()):
        g.eval()
        cdim = g.condition_dim
        z_lo, z_hi = -torch.ones(2, g.latent_dim), torch.ones(2, g.latent_dim)
        c_mid = torch.randn(2, cdim)
        c_lo, c_hi = c_mid - 0.05, c_mid + 0.05
        lb, ub = bounds.compute_bounds(g, (z_lo, c_lo), (z_hi, c_hi), method=method)
        assert lb.shape == ub.shape == (2, *g.image_shape)
        for _ in range(20):
            z = z_lo + (z_hi - z_lo) * torch.rand_like(z_lo)
            c = c_lo + (c_hi - c_lo) * torch.rand_like(c_lo)
            out = g(z, c)
            assert (out >= lb - 1e-5).all() and (out <= ub + 1e-5).all()
