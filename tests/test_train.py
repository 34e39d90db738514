"""`python -m spvt_rl.train` end to end on the authors' CARLA models (smoke sizes), multirun, and
the sweep table."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.models.checkpoint import load_module
from spvt_rl.tasks import make_task
from spvt_rl.train import run
from spvt_rl.verify.states import (
    StateSelection,
    load_initial_states,
    split_initial_states,
    verification_states,
)
from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.reference

FAST = [
    "preset=smoke",
    "train.threads=1",
    "train.progress=false",
    "verify.progress=false",
    "curriculum.k_start=3",
    "curriculum.k_end=4",
]


def _cfg(ref: Path, *extra: str):
    return compose(["task=carla_ref", f"task.reference_dir={ref}", *FAST, *extra])


def _selection(cfg) -> StateSelection:
    return StateSelection.from_config(cfg)


def test_train_command_writes_the_comparison(carla_reference_dir, spvt_home, tmp_path):
    out = tmp_path / "run"
    results = run(_cfg(carla_reference_dir, "verify.n=16", "verify.k_max=5"), out)
    for name in ("spv_steps.csv", "spv_curve.csv", "spv_curve.png", "summary.md",
                 "controller.pt", "results.json", "training.json", "spv_states.pt"):  # fmt: skip
        assert (out / name).is_file(), name
    # spv_states.pt (task units) reloads through verify.initial_states to the states SPV used
    cfg = _cfg(carla_reference_dir, "verify.n=16", "verify.k_max=5")
    task = make_task(cfg.task)
    spv = split_initial_states(_selection(cfg), task)[1]
    reloaded = load_initial_states(out / "spv_states.pt", task)
    assert reloaded.shape == spv.shape
    assert torch.allclose(reloaded.double(), spv.double(), rtol=0, atol=1e-6)
    header = (out / "spv_steps.csv").read_text().splitlines()[0]
    assert header == "anchor,spvt"
    assert set(results["controllers"]) == {"anchor", "spvt"}
    spvt = results["controllers"]["spvt"]
    assert 0.0 <= spvt["verified_K5"] <= 1.0 and spvt["imitation_mse"] >= 0
    # the final SPV reports the dynamics-only line and the vacuity verdict per controller
    for row in results["controllers"].values():
        assert 0.0 <= row["dynamics_only_K5"] <= 1.0 and isinstance(row["vacuous"], bool)
        assert row["crown_width_median"] >= row["sampled_width_median"] - 1e-9
    assert json.loads((out / "results.json").read_text())["controllers"]["spvt"]["max_gain_k"] >= 0
    # the trained controller reloads from its self-describing checkpoint
    ctrl = load_module(out / "controller.pt")
    assert sum(p.numel() for p in ctrl.parameters()) > 0
    history = json.loads((out / "training.json").read_text())["history"]
    assert [h["K"] for h in history] == [3, 4]
    assert "SPVT training" in (out / "summary.md").read_text()


def test_spv_states_are_held_out_of_the_training_pool(carla_reference_dir):
    cfg = _cfg(carla_reference_dir, "verify.n=500")
    task = make_task(cfg.task)
    draw, spv, _ = split_initial_states(_selection(cfg), task)
    train = draw(20000, torch.Generator().manual_seed(0))
    spv_rows = {tuple(r) for r in spv.tolist()}
    assert len(spv_rows) == 500
    assert not spv_rows & {tuple(r) for r in train.tolist()}
    # the same seed holds out the same states (a sweep compares on identical states)
    assert torch.equal(spv, split_initial_states(_selection(cfg), task)[1])
    # a smaller SPV uses the first of the same held-out states, never trained on either
    small = split_initial_states(_selection(_cfg(carla_reference_dir, "verify.n=100")), task)[1]
    assert torch.equal(small, spv[:100])
    held = split_initial_states(_selection(_cfg(carla_reference_dir, "verify.n=2000")), task)[1]
    assert not {tuple(r) for r in held.tolist()} & {tuple(r) for r in train.tolist()}
    # `verify.initial_states=heldout` re-checks a trained controller on exactly those states
    again, text = verification_states(
        _selection(_cfg(carla_reference_dir, "verify.n=500", "verify.initial_states=heldout")), task
    )
    assert torch.equal(again, spv) and "held out" in text


def test_heldout_states_need_a_finite_pool():
    cfg = compose(["task=lane", "verify.initial_states=heldout"])
    with pytest.raises(ValueError, match="finite pool"):
        verification_states(_selection(cfg), make_task(cfg.task))


def _cli(args: list[str], env_home: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "SPVT_HOME": str(env_home), "PYTHONPATH": str(REPO_ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "spvt_rl.train", *args], cwd=cwd, env=env,
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_sweep_and_table(carla_reference_dir, tmp_path, launcher):
    """The README's sweep, run from a fresh folder without overriding hydra.sweep.dir."""
    args = [
        "-m", "task=carla_ref", f"task.reference_dir={carla_reference_dir}", *FAST,
        "train.epochs=1", "train.batches_per_epoch=1", "train.batch_size=4",
        "verify.n=8", "verify.k_max=3", "curriculum.k_start=3", "curriculum.k_end=3",
        "loss.lambda_safety=0.5,1.0",
    ]  # fmt: skip
    if launcher == "joblib":  # parallel jobs; SPV is covered by the basic-launcher run
        args += ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "train.spv=false"]
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    proc = _cli(args, tmp_path / "home", cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep_dir,) = (cwd / "multirun" / "train").iterdir()  # multirun/train/<date_time>
    # readable job folders: <num>_<overrides, sorted by key> (paths such as task.reference_dir left out)
    names = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir())
    assert [n.split("_", 1)[0] for n in names] == ["0", "1"]
    for name, value in zip(names, ("0.5", "1.0")):
        assert f"loss.lambda_safety={value}" in name.split("_", 1)[1].split(","), name
        assert "reference_dir" not in name
    jobs = sorted(p.parent for p in sweep_dir.rglob("results.json"))
    assert len(jobs) == 2
    table = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / "sweep_table.py"), str(sweep_dir), "--k", "3"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert "loss.lambda_safety" in table and "spvt LB K=3" in table
    if launcher == "basic":
        assert "n/a" not in table.splitlines()[2]  # lower bounds present
    assert (sweep_dir / "sweep_table.csv").read_text().count("\n") == 3  # header + 2 jobs
