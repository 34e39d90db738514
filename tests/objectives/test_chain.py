"""The design card's chain: generator and policy as TensorDict modules, the bound modules on
the same models (containment), and SafetyLoss built from chain modules with renamed keys."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from spvt_rl.models.chain import generator_module, policy_module
from spvt_rl.objectives import SafetyLoss
from spvt_rl.verify.modules import ActionBounds, ReachBounds
from tests.objectives.tiny_task import TinyLaneTask, tiny_models

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny matrices


@pytest.fixture
def chain():
    task = TinyLaneTask()
    gen, ctrl = tiny_models(0)
    return task, gen.double(), ctrl.double()


def test_chain_computes_the_closed_loop_step(chain) -> None:
    task, gen, ctrl = chain
    states = task.sample_initial_states(16, torch.Generator().manual_seed(0)).double()
    z = task.sample_latent(16, torch.Generator().manual_seed(1)).double()
    seq = TensorDictSequential(
        generator_module(gen, task.condition, in_keys=("s", "z"), out_key="obs"),
        policy_module(ctrl, in_key="obs", out_key="act"),
    )
    td = seq(TensorDict({"s": states, "z": z}, [16]))
    torch.testing.assert_close(td["act"], ctrl(gen(z, task.condition(states))))
    with pytest.raises(ValueError, match="batch shape"):
        seq(TensorDict({"s": states[:4], "z": z[:4, None].expand(4, 2, -1)}, [4]))


@pytest.mark.parametrize("method", ["ibp", "crown"])
def test_action_bounds_contain_sampled_actions(chain, method: str) -> None:
    """Monte Carlo: states in the box and latents in the latent box act inside the box."""
    task, gen, ctrl = chain
    rng = torch.Generator().manual_seed(2)
    centre = task.sample_initial_states(8, rng).double()
    half = torch.tensor([0.05, 0.01], dtype=torch.float64)
    bounds = ActionBounds(generator_module(gen, task.condition), policy_module(ctrl), task,
                          method=method)  # fmt: skip
    td = bounds(TensorDict({"state_box": {"low": centre - half, "high": centre + half}}, [8]))
    a_lo, a_hi = td["action_box", "low"], td["action_box", "high"]
    assert (a_lo <= a_hi).all() and (a_hi - a_lo < 2).any()  # informative somewhere
    for _ in range(20):
        s = centre + (2 * torch.rand(centre.shape, generator=rng, dtype=torch.float64) - 1) * half
        z = task.sample_latent(8, rng).double()
        a = ctrl(gen(z, task.condition(s)))
        assert (a >= a_lo - 1e-9).all() and (a <= a_hi + 1e-9).all()
    with pytest.raises(ValueError, match="low > high"):
        bounds(TensorDict({"state_box": {"low": centre + half, "high": centre - half}}, [8]))


def test_reach_bounds_contain_sampled_trajectories(chain) -> None:
    """Falsification-style check: K steps with random latents stay in the step-K box, and a
    state the module calls safe for K steps has no sampled trajectory that leaves the set."""
    task, gen, ctrl = chain
    rng = torch.Generator().manual_seed(3)
    states = task.sample_initial_states(12, rng).double()
    k = 6
    reach = ReachBounds(gen, ctrl, task, horizon=k, method="crown")
    td = reach(TensorDict({"state": states}, [12]))
    lo, hi, steps = td["reach", "low"], td["reach", "high"], td["verified_steps"]
    for _ in range(10):
        s = states.clone()
        ever_unsafe = torch.zeros(12, dtype=torch.bool)
        for _ in range(k):
            z = task.sample_latent(12, rng).double()
            s = task.step(s, ctrl(gen(z, task.condition(s))))
            ever_unsafe |= ~task.box_is_safe(s, s)
        assert (s >= lo - 1e-9).all() and (s <= hi + 1e-9).all()
        assert not (ever_unsafe & (steps >= k)).any()


def test_bound_modules_name_the_keys_they_take(chain) -> None:
    task, gen, ctrl = chain
    with pytest.raises(ValueError, match=r"ActionBounds takes 2 in_keys \(state low, state high\)"):
        ActionBounds(gen, ctrl, task, in_keys=("lo",))
    with pytest.raises(ValueError, match=r"ReachBounds takes 1 in_keys .* 3 out_keys"):
        ReachBounds(gen, ctrl, task, out_keys=("lo", "hi"))


def test_safety_loss_from_chain_modules_with_renamed_keys_trains(chain) -> None:
    task, gen, ctrl = chain
    gen, ctrl = gen.float(), ctrl.float()
    loss = SafetyLoss(generator_module(gen, task.condition), policy_module(ctrl), task,
                      horizon=4, bounds="crown")  # fmt: skip
    loss.set_keys(state=("batch", "initial_state"), eta="hardness")
    states = task.sample_initial_states(16, torch.Generator().manual_seed(4))
    opt = torch.optim.SGD(ctrl.parameters(), lr=0.1)
    before = [p.detach().clone() for p in ctrl.parameters()]
    td = TensorDict({("batch", "initial_state"): states}, [16])
    out = loss(td)
    out["loss_safety"].backward()
    opt.step()
    assert torch.isfinite(out["loss_safety"]) and "hardness" in td
    assert any(not torch.equal(b, p) for b, p in zip(before, ctrl.parameters(), strict=True))
    assert not any(p.requires_grad for p in loss.generator.parameters())  # g stays frozen
