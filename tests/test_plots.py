"""The PNG writers draw on their own `Figure` (no pyplot): a caller's matplotlib backend is left
as it was, and each file is a real PNG."""

from __future__ import annotations

import matplotlib
import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.data.dataset import save_image_grid
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.reports.assumption1 import plot_mse_vs_latent_dim
from spvt_rl.reports.generator import save_preview
from spvt_rl.tasks import make_task

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def svg_backend():
    before = matplotlib.get_backend()
    matplotlib.use("svg")
    yield "svg"
    matplotlib.use(before)


def test_plots_keep_the_callers_backend(svg_backend, tmp_path):
    task = make_task(compose(["task=lane"]).task)
    images = torch.rand(4, *task.image_shape) * 2 - 1
    states = task.sample_initial_states(4, torch.Generator().manual_seed(0))
    rows = [{"latent_dim": d, "mse_mean": 0.01 / d, "mse_max": 0.05 / d} for d in (2, 4, 8)]
    gen = MLPGenerator(task.latent_dim, task.condition_dim, task.image_shape, hidden=(8,))
    paths = [
        plot_mse_vs_latent_dim(tmp_path / "mse.png", rows, "lane"),
        save_preview(
            tmp_path / "g.png", gen, None, images, task.condition(states), task.latent_bound,
            n_states=2, n_samples=2,
        ),
    ]  # fmt: skip
    save_image_grid(tmp_path / "grid.png", task, images, states, count=3, cols=2)
    paths.append(tmp_path / "grid.png")
    assert matplotlib.get_backend().lower() == svg_backend
    for path in paths:
        assert path.read_bytes()[:8] == PNG, path
