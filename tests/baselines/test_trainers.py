"""Each baseline (`trainer=sac_rcbf`, `respo`, `vsrl`) trains a few steps from the anchor on a
real task, and its controller goes through the same SPV path as SPVT's: reach-box containment
of sampled closed loops, and no verified state with a falsifying latent sequence."""

from __future__ import annotations

import json

import pytest
import torch

from spvt_rl.artifacts.models import load_models
from spvt_rl.artifacts.trainer import build_trainer
from spvt_rl.config import compose
from spvt_rl.models.checkpoint import load_module
from spvt_rl.tasks import make_task
from spvt_rl.trainers.checks import TrainingInfeasible
from spvt_rl.verify.falsify import FalsifySettings, check_disjoint, falsify
from spvt_rl.verify.reach import reach
from spvt_rl.workflows.train import CONTROLLER_FILE, run_training

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FAST = [
    "task=lane", "preset=smoke", "train.progress=false", "verify.progress=false",
    "data.progress=false", "gan.progress=false", "pretrain.progress=false",
    "verify.n=16", "verify.k_max=8", "train.threads=1",
]  # fmt: skip
F64 = torch.float64


def _cfg(home, *extra):
    return compose([*FAST, f"home={home}", *extra])


@pytest.mark.parametrize("kind", ["sac_rcbf", "respo", "vsrl"])
def test_baseline_trains_and_verifies_through_the_spv_path(kind, home, tmp_path):
    # smoke sizes collect 2 batches: the baselines' actors move after 1 batch of critic fitting
    warmup = {"sac_rcbf": "critic_warmup_batches", "respo": "critic_warmup_updates"}
    extra = [f"trainer.{warmup[kind]}=1"] if kind in warmup else []
    cfg = _cfg(home, f"trainer={kind}", *extra)
    out = tmp_path / kind
    results = run_training(cfg, out)
    assert results["trainer"] == kind
    assert set(results["controllers"]) == {"anchor", kind}
    history = json.loads((out / "training.json").read_text())["history"]
    assert len(history) == 2 and all(h["seconds"] >= 0 for h in history)

    task = make_task(cfg.task)
    generator, anchor = load_models(cfg, task)
    trained = load_module(out / CONTROLLER_FILE).eval()
    moved = any(
        not torch.equal(a, b) for a, b in zip(anchor.state_dict().values(),
                                              trained.state_dict().values())
    )  # fmt: skip
    if kind == "vsrl":
        # over the whole input box the action bound is saturated: tanh's gradient is ~1e-6,
        # so VSRL barely moves the anchor (its honest outcome on image inputs)
        assert all(h["safety"] > 0 for h in history)
    else:
        assert moved, f"{kind} did not change the anchor's weights"

    # the same reach and falsifier SPV uses, in float64, on states near the lane edge
    gen, ctrl = generator.to(F64).eval(), trained.to(F64).eval()
    s0 = task.sample_initial_states(24, torch.Generator().manual_seed(3)).to(F64)
    s0[:8, 0] = s0[:8, 0].sign() * 0.75
    K = 6
    res = reach(gen, ctrl, task, s0, s0, K, "crown")
    fal = falsify(gen, ctrl, task, s0, K, FalsifySettings(samples=8, pgd_steps=6), seed=2)
    check_disjoint(res.verified_steps, fal.first_unsafe, kind)
    # containment: closed loops under random latents stay inside the step boxes
    assert res.propagated[K].any()
    g = torch.Generator().manual_seed(4)
    s = s0.repeat(32, 1)
    for k in range(K):
        z = task.sample_latent(s.shape[0], g, dtype=F64)
        z[: s.shape[0] // 2] = z[: s.shape[0] // 2].sign() * task.latent_bound
        with torch.no_grad():
            a = ctrl(gen(z, task.condition(s)))
        s = task.step(s, a)
        mask = res.propagated[k + 1].repeat(32)
        for x, lo, hi in ((a, res.action_lower[k], res.action_upper[k]),
                          (s, res.lower[k + 1], res.upper[k + 1])):  # fmt: skip
            inside = (x >= lo.repeat(32, 1)) & (x <= hi.repeat(32, 1))
            assert inside[mask].all(), f"{kind}: a sampled closed loop left a step-{k + 1} box"


def test_vsrl_reports_that_it_cannot_verify_the_drone_images(home):
    cfg = compose([f"home={home}", "task=drone", "preset=smoke", "trainer=vsrl"])
    with pytest.raises(TrainingInfeasible, match=r"\[-1, 1\]\^4096.*drone"):
        build_trainer(cfg, make_task(cfg.task), None, None, None, None, None, 0.0)


def test_sac_rcbf_refuses_a_task_without_a_one_dimensional_constraint(home):
    cfg = compose([f"home={home}", "task=drone", "preset=smoke", "trainer=sac_rcbf"])
    with pytest.raises(ValueError, match="bicycle path-following"):
        build_trainer(cfg, make_task(cfg.task), None, torch.nn.Linear(1, 1), None, None, None, 0.0)


@pytest.mark.parametrize("kind", ["sac_rcbf", "respo"])
def test_a_stopped_baseline_resumes_from_its_checkpoint(kind, home, tmp_path):
    cfg = _cfg(home, f"trainer={kind}", "train.spv=false", "train.stop_after=1")
    stopped = run_training(cfg, tmp_path / "first")
    assert stopped["stopped_at"] == 1
    cfg = _cfg(home, f"trainer={kind}", "train.spv=false", "train.resume=true")
    results = run_training(cfg, tmp_path / "second")
    history = json.loads((tmp_path / "second" / "training.json").read_text())["history"]
    assert [h["update"] for h in history] == [1, 2]  # the first batch came from the checkpoint
    assert results["trainer"] == kind
