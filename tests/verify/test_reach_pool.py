"""Reach chunks in spawned processes: the same counts as in one process, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks import make_task
from spvt_rl.verify.spv import resolve_workers, run_spv, verify_controller


def test_two_reach_processes_give_the_counts_of_one_process(tmp_path):
    # the package's lane task (a spawned process re-imports what it unpickles, so no class
    # defined in a conftest) with small random networks
    task = make_task({"name": "lane"})
    torch.manual_seed(0)
    gen = MLPGenerator(task.latent_dim, task.condition_dim, task.image_shape, hidden=(16,))
    ctrl = MLPController(task.image_shape, task.action_dim, hidden=(8,))
    gen, ctrl = gen.double().eval(), ctrl.double().eval()
    states = task.sample_initial_states(24, torch.Generator().manual_seed(3)).double()
    alone = verify_controller(gen, ctrl, task, states, 12, "crown", chunk_size=5, progress=False)
    assert len(set(alone.tolist())) > 2  # a horizon where the counts differ between states
    pooled = run_spv(
        gen, {"c": ctrl}, task, states, 12, out_dir=tmp_path, workers=2, chunk_size=5,
        progress=False, falsify_options={"enabled": False},
    )  # fmt: skip
    np.testing.assert_array_equal(pooled["c"].verified_steps, alone)
    assert "reach processes: 2" in (tmp_path / "summary.md").read_text()


def test_workers_setting_is_checked_and_auto_follows_threads_and_device():
    assert resolve_workers("auto", 8, "cuda") == 1
    assert resolve_workers("auto", 1, "cpu") == 1  # one chunk: nothing to share
    assert resolve_workers("auto", 8, "cpu") == min(torch.get_num_threads(), 8)
    assert resolve_workers(3, 8, "cpu") == 3
    for bad in (0, -1, 1.5, "many", True):
        with pytest.raises(ValueError, match=r"verify\.workers"):
            resolve_workers(bad, 8, "cpu")
