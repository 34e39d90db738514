"""Bad input gets a clear error that names the problem."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.bounds import BoundsError, UnsupportedOperationError, compute_bounds


def _net():
    return nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2)).eval()


def test_unsupported_module_names_type_and_path():
    net = nn.Sequential(nn.Linear(3, 4), nn.GELU(), nn.Linear(4, 2))
    x = torch.zeros(2, 3)
    with pytest.raises(UnsupportedOperationError, match=r"GELU at '1'"):
        compute_bounds(net, x, x + 1)


def test_unsupported_function_names_op_and_module():
    class Inner(nn.Module):
        def forward(self, x):
            return torch.sin(x)

    class Outer(nn.Module):
        def __init__(self):
            super().__init__()
            self.block = Inner()

        def forward(self, x):
            return self.block(x) + 1

    x = torch.zeros(2, 3)
    with pytest.raises(UnsupportedOperationError, match=r"sin.*block"):
        compute_bounds(Outer(), x, x + 1)


def test_product_of_two_inputs_is_rejected():
    class Bilinear(nn.Module):
        def forward(self, a, b):
            return a * b

    x = torch.zeros(2, 3)
    with pytest.raises(UnsupportedOperationError, match="product of two input-dependent"):
        compute_bounds(Bilinear(), (x, x), (x + 1, x + 1))


def test_batchnorm_in_training_mode_raises_and_keeps_statistics():
    net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.ReLU()).train()
    before = net[1].running_mean.clone()
    x = torch.randn(5, 3)
    with pytest.raises(UnsupportedOperationError, match=r"BatchNorm1d at '1' is in training mode"):
        compute_bounds(net, x, x + 1)
    assert torch.equal(net[1].running_mean, before)


def test_lower_above_upper_names_the_index():
    x = torch.zeros(2, 3)
    hi = x.clone()
    hi[1, 2] = -0.5
    with pytest.raises(BoundsError, match=r"lower > upper at index \(1, 2\)"):
        compute_bounds(_net(), x, hi)


def test_shape_mismatch_and_missing_batch_dimension():
    with pytest.raises(BoundsError, match="shape"):
        compute_bounds(_net(), torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(BoundsError, match="batch dimension"):
        compute_bounds(_net(), torch.zeros(3), torch.ones(3))
    with pytest.raises(BoundsError, match="batch size"):
        compute_bounds(
            nn.Bilinear(3, 3, 1),
            (torch.zeros(2, 3), torch.zeros(3, 3)),
            (torch.ones(2, 3), torch.ones(3, 3)),
        )


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_infinite_bounds(bad):
    x = torch.zeros(2, 3)
    hi = x + 1
    hi[0, 1] = bad
    with pytest.raises(BoundsError, match="NaN or infinite"):
        compute_bounds(_net(), x, hi)


def test_wrong_number_of_inputs_and_unknown_method():
    x = torch.zeros(2, 3)
    with pytest.raises(UnsupportedOperationError, match="takes 1 inputs but 2 boxes"):
        compute_bounds(_net(), (x, x), (x, x))
    with pytest.raises(BoundsError, match="unknown bound method 'deeppoly'"):
        compute_bounds(_net(), x, x, method="deeppoly")


def test_mixed_dtypes_are_refused():
    with pytest.raises(BoundsError, match="dtype"):
        compute_bounds(_net(), torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.float64))


def test_reshape_that_mixes_samples_is_refused():
    class Mix(nn.Module):
        def forward(self, x):
            return x.reshape(1, -1)

    x = torch.zeros(2, 3)
    with pytest.raises(UnsupportedOperationError, match="batch"):
        compute_bounds(Mix(), x, x + 1)
