"""The Assumption-1 command: epsilon next to the generator, reuse, the latent-size sweep."""

from __future__ import annotations

import json

import pytest

import spvt_rl.artifacts.assumption1 as inv
from spvt_rl import invert
from spvt_rl.artifacts.generator import ASSUMPTION1_FILE, ensure_generator, generator_artifact
from spvt_rl.artifacts.models import resolve_image_eps
from spvt_rl.config import compose
from spvt_rl.tasks import make_task

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_invert_writes_epsilon_that_the_verifier_reads(home, tmp_path, spvt_log):
    cfg = compose(["task=lane", "preset=smoke", f"home={home}"])
    (summary,) = invert.run(cfg, tmp_path)
    artifact = generator_artifact(cfg)
    stored = json.loads((artifact / ASSUMPTION1_FILE).read_text())
    assert stored["epsilon_linf"] == summary["epsilon_linf"] == stored["linf_max"]
    assert 0 < stored["mse_mean"] <= stored["mse_max"]
    assert stored["linf_q50"] <= stored["linf_q95"] <= stored["epsilon_linf"] <= 2.0
    assert stored["n_images"] <= cfg.invert.max_images
    assert (tmp_path / "assumption1_per_image.csv").is_file()

    task = make_task(cfg.task)
    eps = resolve_image_eps("auto", task, ensure_generator(cfg))
    assert eps == pytest.approx(stored["epsilon_linf"])
    assert inv.epsilon_for_generator(cfg) == pytest.approx(eps)

    spvt_log.clear()
    invert.run(cfg, tmp_path / "again")  # same settings: the stored summary is reused
    assert "reusing" in spvt_log.text


def test_latent_dimension_sweep(home, tmp_path):
    cfg = compose(["task=lane", "preset=smoke", f"home={home}", "invert.latent_dims=[2,4]"])
    rows = invert.run(cfg, tmp_path)
    assert [r["latent_dim"] for r in rows] == [2, 4]
    assert (tmp_path / "mse_vs_latent_dim.png").is_file()
    table = (tmp_path / "mse_vs_latent_dim.csv").read_text().splitlines()
    assert table[0].startswith("latent_dim,mse_mean") and len(table) == 3
    assert len({r["generator"] for r in rows}) == 2  # one cached generator per latent size


def test_invert_refuses_tasks_without_real_images(tmp_path, carla_reference_dir):
    cfg = compose(["task=carla_ref", f"task.reference_dir={carla_reference_dir}"])
    with pytest.raises(ValueError, match="no real held-out images"):
        invert.run(cfg, tmp_path)
