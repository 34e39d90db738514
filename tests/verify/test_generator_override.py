"""`verify.generator=<generator.pt>` and `name:path` controllers: checkpoints re-verified and
re-evaluated by path (issue 17's shipped-results commands), on smoke-size lane models."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from spvt_rl.artifacts.models import load_generator_file
from spvt_rl.config import compose
from spvt_rl.evaluate import run as evaluate_run
from spvt_rl.models.checkpoint import save_checkpoint
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks import make_task
from spvt_rl.verify.command import run
from spvt_rl.verify.report import SUMMARY_JSON


@pytest.fixture(scope="module")
def lane():
    return make_task(compose(["task=lane"]).task)


def _generator_file(task, folder, latent_dim=None):
    torch.manual_seed(0)
    dim = task.latent_dim if latent_dim is None else latent_dim
    arch = {
        "kind": "mlp_generator",
        "latent_dim": dim,
        "condition_dim": task.condition_dim,
        "image_shape": list(task.image_shape),
        "hidden": [8],
    }
    gen = MLPGenerator(dim, task.condition_dim, task.image_shape, hidden=(8,))
    return save_checkpoint(folder / "generator.pt", gen, arch)


def _controller_files(task, folder):
    arch = {
        "kind": "mlp_controller",
        "image_shape": list(task.image_shape),
        "action_dim": task.action_dim,
        "hidden": [8],
    }
    paths = {}
    for i, name in enumerate(("anchor", "spvt")):
        torch.manual_seed(i + 1)
        ctrl = MLPController(task.image_shape, task.action_dim, hidden=(8,))
        paths[name] = save_checkpoint(folder / f"{name}.pt", ctrl, arch)
    return paths


def test_load_generator_file_checks_the_latent_size(lane, tmp_path):
    path = _generator_file(lane, tmp_path)
    gen = load_generator_file(path, lane)
    assert not gen.training and gen.artifact_dir == tmp_path and gen.latent_dim == lane.latent_dim
    with pytest.raises(ValueError, match="latent size 4"):
        load_generator_file(_generator_file(lane, tmp_path / "other", latent_dim=4), lane)
    with pytest.raises(FileNotFoundError, match=r"verify\.generator"):
        load_generator_file(tmp_path / "missing.pt", lane)


def test_verify_and_evaluate_take_checkpoint_paths(lane, tmp_path, spvt_home):
    models = tmp_path / "results" / "lane"
    gen_path = _generator_file(lane, models)
    ctrl = _controller_files(lane, models)
    specs = f"[anchor:{ctrl['anchor']},spvt:{ctrl['spvt']}]"
    cfg = compose(
        [
            "task=lane", "preset=smoke", f"verify.generator={gen_path}",
            f"verify.controllers={specs}", "verify.n=6", "verify.k_max=4",
            "verify.progress=false", "verify.threads=1", "verify.falsify.enabled=false",
        ]
    )  # fmt: skip
    out = tmp_path / "verify"
    results = run(cfg, out)
    assert set(results) == {"anchor", "spvt"}
    with (out / "spv_steps.csv").open() as fh:
        assert next(csv.reader(fh)) == ["anchor", "spvt"]
    verdicts = json.loads((out / SUMMARY_JSON).read_text())
    assert set(verdicts["controllers"]) == {"anchor", "spvt"}
    assert not spvt_home.exists() or not any(spvt_home.rglob("generator.pt"))  # nothing trained
    cfg = compose(["task=lane", "preset=smoke", f"controllers={specs}", "evaluate.episodes=2"])
    summary = evaluate_run(cfg, tmp_path / "evaluate")
    assert set(summary) == {"anchor", "spvt"}
