"""The compute_bounds interface: method names, options that must not change results, dtypes,
devices, the Hydra bound configs, and the adjoint rules behind the backward pass."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from spvt_rl.bounds import compute_bounds
from spvt_rl.bounds.ops.linear import Conv2dOp, ConvTranspose2dOp, DenseOp, ScaleOp
from spvt_rl.bounds.ops.structure import ConcatOp, ReshapeOp, SumOp
from spvt_rl.config import compose_with, to_container
from tests.bounds.nets import build, random_boxes

D = torch.float64


@pytest.fixture(scope="module")
def residual_case():
    gen = torch.Generator().manual_seed(7)
    net, shapes = build("residual", gen)
    lows, highs = random_boxes(shapes, 5, gen, max_radius=0.6)
    return net, lows[0], highs[0]


@pytest.mark.parametrize(
    ("alias", "canonical"),
    [("crown_ibp", "crown-ibp"), ("alpha_crown", "alpha-crown"), ("CROWN", "crown")],
)
def test_method_spellings(residual_case, alias, canonical):
    net, lo, hi = residual_case
    a = compute_bounds(net, lo, hi, alias, alpha_iterations=2)
    b = compute_bounds(net, lo, hi, canonical, alpha_iterations=2)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize(
    "options",
    [dict(max_batch=2), dict(max_spec=3), dict(sparse=False), dict(memory_budget_mb=0.01)],
)
def test_work_splitting_options_do_not_change_crown(residual_case, options):
    net, lo, hi = residual_case
    ref = compute_bounds(net, lo, hi, "crown")
    got = compute_bounds(net, lo, hi, "crown", **options)
    assert torch.allclose(ref[0], got[0], atol=1e-12) and torch.allclose(ref[1], got[1], atol=1e-12)


def test_crown_neuron_cap_falls_back_to_ibp_intermediates(residual_case):
    net, lo, hi = residual_case
    capped = compute_bounds(net, lo, hi, "crown", crown_max_neurons=0)
    crown_ibp = compute_bounds(net, lo, hi, "crown-ibp")
    assert torch.allclose(capped[0], crown_ibp[0]) and torch.allclose(capped[1], crown_ibp[1])


def test_float64_boxes_compute_in_float64_for_a_float32_module():
    gen = torch.Generator().manual_seed(1)
    net, shapes = build("two_input", gen)
    lows, highs = random_boxes(shapes, 3, gen)
    lb64, ub64 = compute_bounds(net, tuple(lows), tuple(highs), "crown")
    net.float()
    lb, ub = compute_bounds(net, tuple(lows), tuple(highs), "crown")
    assert lb.dtype == torch.float64
    assert torch.allclose(lb, lb64, atol=1e-6) and torch.allclose(ub, ub64, atol=1e-6)
    # ... and exactly the float64 computation with the float32 weights
    lb_ref, ub_ref = compute_bounds(net.double(), tuple(lows), tuple(highs), "crown")
    assert torch.equal(lb, lb_ref) and torch.equal(ub, ub_ref)


def test_alpha_crown_works_under_inference_mode(residual_case):
    net, lo, hi = residual_case
    ref = compute_bounds(net, lo, hi, "alpha-crown", alpha_iterations=3)
    with torch.inference_mode():
        got = compute_bounds(net, lo, hi, "alpha-crown", alpha_iterations=3)
    assert torch.allclose(ref[0], got[0]) and torch.allclose(ref[1], got[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(residual_case):
    net, lo, hi = residual_case
    ref = compute_bounds(net, lo, hi, "crown")
    got = compute_bounds(net.cuda(), lo.cuda(), hi.cuda(), "crown")
    net.cpu()
    assert torch.allclose(ref[0], got[0].cpu(), atol=1e-9)


def test_bound_configs_name_their_method_and_options():
    for name, method in [
        ("ibp", "ibp"),
        ("crown", "crown"),
        ("crown_ibp", "crown-ibp"),
        ("alpha_crown", "alpha-crown"),
    ]:
        # composed, not read raw: a bounds file may read the task's values (crown_max_neurons)
        cfg = to_container(compose_with({"bounds": name}, {}).bounds)
        method_name = cfg.pop("method")
        assert method_name == method
        x = torch.zeros(1, 3, dtype=D)
        net = build("relu_mlp", torch.Generator().manual_seed(0))[0]
        compute_bounds(net, x, x + 0.1, method_name, **cfg)  # every option is accepted


# --- adjoints: <A, op(x)> = <backward(A), x> for the linear part of each affine op ----------
def _check_adjoint(op, x, *, extra_inputs=()):
    gen = torch.Generator().manual_seed(0)
    ins = (x, *extra_inputs)
    y = op.forward(*ins)
    bias_free = op.forward(*[torch.zeros_like(t) for t in ins])
    A = torch.randn(1, 5, *y.shape[1:], generator=gen, dtype=D)
    A_ins, bias = op.backward(A)
    lhs = (A[0] * y[0]).flatten(1).sum(1)
    rhs = sum((a[0] * t[0]).flatten(1).sum(1) for a, t in zip(A_ins, ins))
    const = (A[0] * bias_free[0]).flatten(1).sum(1)
    assert torch.allclose(lhs, rhs + const, atol=1e-10)
    if bias is not None:
        assert torch.allclose(bias[0], const, atol=1e-10)


def test_adjoints_of_affine_ops():
    gen = torch.Generator().manual_seed(1)

    def r(*shape):
        return torch.randn(*shape, generator=gen, dtype=D)

    _check_adjoint(DenseOp((0,), (4,), "d", weight=r(4, 3), bias=r(4)), r(1, 3))
    conv = Conv2dOp(
        (0,), (4, 3, 3), "c", weight=r(4, 2, 3, 3), bias=r(4), stride=(2, 2), padding=(1, 1),
        in_shape=(2, 6, 5),
    )  # fmt: skip
    assert F.conv2d(r(1, 2, 6, 5), conv.weight, stride=2, padding=1).shape[1:] == conv.shape
    _check_adjoint(conv, r(1, 2, 6, 5))
    w = r(3, 2, 3, 4)
    out = F.conv_transpose2d(r(1, 3, 4, 4), w, stride=2, padding=1, output_padding=1).shape[1:]
    convt = ConvTranspose2dOp(
        (0,), tuple(out), "t", weight=w, bias=r(2), stride=(2, 2), padding=(1, 1),
        output_padding=(1, 1), in_shape=(3, 4, 4),
    )  # fmt: skip
    _check_adjoint(convt, r(1, 3, 4, 4))
    _check_adjoint(ScaleOp((0,), (3, 2, 2), "s", scale=r(3, 1, 1), shift=r(3, 1, 1)), r(1, 3, 2, 2))
    _check_adjoint(ReshapeOp((0,), (6,), "v", in_shape=(2, 3)), r(1, 2, 3))
    _check_adjoint(
        ConcatOp((0, 1), (5,), "k", dim=0, sizes=(2, 3)), r(1, 2), extra_inputs=(r(1, 3),)
    )
    _check_adjoint(SumOp((0, 1), (3,), "a", signs=(1.0, -1.0)), r(1, 3), extra_inputs=(r(1, 3),))
