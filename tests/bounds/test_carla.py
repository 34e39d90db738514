"""The authors' CARLA generator + controller: containment over the latent box with fixed states,
and the project's SI-unit wrappers bound exactly like the raw released layout."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from spvt_rl.bounds import compute_bounds
from spvt_rl.models.closed_loop import PerceptionController
from spvt_rl.models.reference import (
    SI_TO_REFERENCE_UNITS,
    load_reference_controller,
    load_reference_generator,
    load_reference_states,
)
from tests.bounds.nets import assert_contains

pytestmark = pytest.mark.reference
METHODS = ("ibp", "crown", "crown-ibp", "alpha-crown")


def _raw_layout(ref_dir) -> nn.Module:
    """generator.model then controller.network on cat([z, d_cm, psi_deg]), as released."""
    g = nn.Sequential(
        nn.Linear(12, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
        nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 128), nn.Tanh(),
    )  # fmt: skip
    state = torch.load(ref_dir / "mlp_generator.pth", map_location="cpu", weights_only=True)
    g.load_state_dict(
        {k.removeprefix("model."): v for k, v in state["generator_state_dict"].items()}
    )
    c = nn.Sequential(
        nn.Linear(128, 64), nn.BatchNorm1d(64), nn.ReLU(),
        nn.Linear(64, 32), nn.BatchNorm1d(32), nn.ReLU(),
        nn.Linear(32, 8), nn.BatchNorm1d(8), nn.ReLU(), nn.Linear(8, 1), nn.Tanh(),
    )  # fmt: skip
    state = torch.load(ref_dir / "pid_controller.pth", map_location="cpu", weights_only=True)
    c.load_state_dict({k.removeprefix("network."): v for k, v in state.items()})
    return nn.Sequential(*g, *c).eval()


@pytest.fixture(scope="module")
def carla(carla_reference_dir):
    pc = PerceptionController(
        load_reference_generator(carla_reference_dir),
        load_reference_controller(carla_reference_dir),
    ).eval()
    states = load_reference_states(carla_reference_dir)
    gen = torch.Generator().manual_seed(0)
    pick = torch.randperm(states.shape[0], generator=gen)[:24]
    return pc, states[pick], _raw_layout(carla_reference_dir)


def _latent(n):
    return torch.full((n, 10), -0.8), torch.full((n, 10), 0.8)


@pytest.mark.parametrize("method", METHODS)
def test_bounds_contain_sampled_latents_with_fixed_states(carla, method):
    pc, states, _ = carla
    z_lo, z_hi = _latent(states.shape[0])
    with torch.no_grad():
        lb, ub = compute_bounds(pc, (z_lo, states), (z_hi, states), method, alpha_iterations=5)
    gen = torch.Generator().manual_seed(1)
    assert_contains(pc, [z_lo, states], [z_hi, states], lb, ub, n=1200, gen=gen, tol=1e-5)
    assert bool((lb >= -1).all() and (ub <= 1).all())


def test_crown_is_tighter_than_ibp_and_alpha_tighter_than_crown(carla):
    pc, states, _ = carla
    z_lo, z_hi = _latent(states.shape[0])
    widths = {}
    with torch.no_grad():
        for method in METHODS:
            lb, ub = compute_bounds(pc, (z_lo, states), (z_hi, states), method)
            widths[method] = ub - lb
        lb, ub = compute_bounds(
            pc, (z_lo, states), (z_hi, states), "crown", intersect_intermediate=False
        )
        widths["crown plain"] = ub - lb
    widths["crown tight"] = widths["crown"]  # the default intersects the intermediates
    assert bool((widths["crown"] <= widths["ibp"] + 1e-6).all())
    assert bool((widths["alpha-crown"] <= widths["crown"] + 1e-6).all())
    # (tighter intermediate bounds need not tighten every output: relaxation choices such as
    # ReLU's adaptive lower slope are not monotone in the bounds; on average they do)
    assert float(widths["crown"].mean()) < 0.9 * float(widths["ibp"].mean())
    assert float(widths["crown tight"].mean()) < float(widths["crown plain"].mean())


@pytest.mark.parametrize("intersect", [False, True])
def test_si_wrappers_bound_like_the_raw_released_layout(carla, intersect):
    pc, states, raw = carla
    # float64 boxes: in float32 the two layouts carry different (sound) rounding budgets, up
    # to 1e-1 apart on this deep net; the layouts' equivalence is what this test is about
    states = states.double()
    z_lo, z_hi = (t.double() for t in _latent(states.shape[0]))
    s_ref = states * torch.tensor(SI_TO_REFERENCE_UNITS, dtype=torch.float64)
    with torch.no_grad():
        a = compute_bounds(pc, (z_lo, states), (z_hi, states), "crown", intersect=intersect)
        x_lo, x_hi = torch.cat([z_lo, s_ref], 1), torch.cat([z_hi, s_ref], 1)
        b = compute_bounds(raw, x_lo, x_hi, "crown", intersect=intersect)
    assert torch.allclose(a[0], b[0], atol=1e-4) and torch.allclose(a[1], b[1], atol=1e-4)


def test_float32_bounds_carry_their_rounding_budget(carla):
    """float32 bounds carry a worst-case float32 rounding budget (sound for the real-number
    network): wider than float64 on this 11-layer net, whose float64 budget is
    ~1e-10. Compare against other CROWN implementations in float64."""
    _, states, raw = carla
    z_lo, z_hi = _latent(states.shape[0])
    s_ref = states * torch.tensor(SI_TO_REFERENCE_UNITS)
    x_lo, x_hi = torch.cat([z_lo, s_ref], 1), torch.cat([z_hi, s_ref], 1)
    with torch.no_grad():
        lb32, ub32 = compute_bounds(raw, x_lo, x_hi, "crown", intersect=False)
        lb64, ub64 = compute_bounds(raw, x_lo.double(), x_hi.double(), "crown", intersect=False)
    # (both are sound; the budget makes float32 wider on average, but the two dtypes pick
    # their relaxations from their own intermediate bounds, so no row order is guaranteed)
    assert float((ub32 - lb32).mean()) >= float((ub64 - lb64).mean())
    # (measured: up to 0.08 lower, 0.44 upper on the raw layout, whose inputs are in cm, deg)
    assert float((lb32 - lb64).abs().max()) < 0.5 and float((ub32 - ub64).abs().max()) < 0.5
