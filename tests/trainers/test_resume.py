"""The train command: a run stopped after one epoch and resumed with train.resume=true ends in
exactly the state of an uninterrupted run (authors' CARLA models, smoke sizes)."""

from __future__ import annotations

import shlex

import pytest
import torch

from spvt_rl.artifacts.models import load_initial_controller
from spvt_rl.config import compose
from spvt_rl.models.checkpoint import load_checkpoint
from spvt_rl.train import run
from spvt_rl.verify.command import run as verify_run


def _cfg(ref, *extra):
    return compose(
        [
            "task=carla_ref", f"task.reference_dir={ref}", "preset=smoke", "train.threads=1",
            "train.progress=false", "train.spv=false", "curriculum.k_start=3",
            "curriculum.k_end=4", "train.epochs=2", "train.batches_per_epoch=1", *extra,
        ]
    )  # fmt: skip


@pytest.mark.reference
def test_interrupted_then_resumed_run_matches_uninterrupted(
    carla_reference_dir, tmp_path, monkeypatch, spvt_log
):
    monkeypatch.setenv("SPVT_HOME", str(tmp_path / "home-a"))
    run(_cfg(carla_reference_dir), tmp_path / "straight")

    monkeypatch.setenv("SPVT_HOME", str(tmp_path / "home-b"))
    stopped = run(_cfg(carla_reference_dir, "train.stop_after=1"), tmp_path / "killed")
    assert stopped["stopped_at"] == 1
    assert not (tmp_path / "killed" / "controller.pt").exists()
    # the stopped run's controller is the checkpoint's, ready for verify on the run's states
    at_stop = load_checkpoint(tmp_path / "killed" / "controller_at_stop.pt")["state_dict"]
    trainer = torch.load(stopped["checkpoint"], weights_only=True)["trainer"]["controller"]
    assert at_stop.keys() == trainer.keys()
    assert all(torch.equal(at_stop[k], trainer[k]) for k in at_stop)
    # the printed verify command runs as printed (small K here)
    printed = spvt_log.text.split("python -m spvt_rl.verify ")[1].splitlines()[0]
    overrides = shlex.split(printed)
    assert f"task.reference_dir={carla_reference_dir}" in overrides
    verify_run(
        compose([*overrides, "verify.k_max=2", "verify.falsify.enabled=false",
                 "verify.progress=false"]),
        tmp_path / "verify_stopped",
    )  # fmt: skip
    assert (tmp_path / "verify_stopped" / "summary.md").is_file()
    run(_cfg(carla_reference_dir, "train.resume=true"), tmp_path / "resumed")

    a = load_checkpoint(tmp_path / "straight" / "controller.pt")["state_dict"]
    b = load_checkpoint(tmp_path / "resumed" / "controller.pt")["state_dict"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_init_from_a_controller_checkpoint_and_mismatch_error(tmp_path):
    from spvt_rl.models.checkpoint import save_checkpoint
    from spvt_rl.models.controller import MLPController

    arch = {"kind": "mlp_controller", "image_shape": [1, 4, 4], "action_dim": 1, "hidden": [8]}
    src = MLPController((1, 4, 4), 1, hidden=(8,))
    save_checkpoint(tmp_path / "c.pt", src, arch)
    dst = MLPController((1, 4, 4), 1, hidden=(8,))
    load_initial_controller(dst, tmp_path / "c.pt")
    assert all(
        torch.equal(a, b) for a, b in zip(src.state_dict().values(), dst.state_dict().values())
    )
    with pytest.raises(ValueError, match="does not match"):
        load_initial_controller(MLPController((1, 4, 4), 1, hidden=(9,)), tmp_path / "c.pt")
