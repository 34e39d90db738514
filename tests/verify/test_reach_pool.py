"""Reach chunks in spawned processes: the same counts as in one process, and clear errors."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks import make_task
from spvt_rl.verify.falsify import FalsifySettings
from spvt_rl.verify.spv import (
    falsify_controller,
    reach_counts,
    reach_pool,
    resolve_workers,
    run_spv,
    verify_controller,
)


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
        progress=False, falsification=None,
    )  # fmt: skip
    np.testing.assert_array_equal(pooled["c"].verified_steps, alone)
    summary = (tmp_path / "summary.md").read_text()
    assert "reach processes: 2" in summary
    # the step-0 widths, the boxes bounded and the falsifier's witnesses do not depend on the
    # process either
    _, widths, bounded = reach_counts(
        gen, ctrl, task, states, 12, "crown", chunk_size=5, progress=False
    )
    search = FalsifySettings(chunk_size=5)
    witnesses = falsify_controller(gen, ctrl, task, states, 40, search, progress=False)
    assert (witnesses >= 0).any()  # random networks leave the lane within 40 steps
    with reach_pool(2) as pool:
        _, pooled_widths, pooled_bounded = reach_counts(
            gen, ctrl, task, states, 12, "crown", chunk_size=5, progress=False, pool=pool
        )
        pooled_witnesses = falsify_controller(
            gen, ctrl, task, states, 40, search, progress=False, pool=pool
        )
    np.testing.assert_array_equal(pooled_widths, widths)
    assert pooled_bounded == bounded > 0
    # run_spv's reach stops early where the dynamics decide: fewer boxes, counted as well
    assert 0 < pooled["c"].boxes_bounded < bounded
    assert f"boxes bounded by the reach: {pooled['c'].boxes_bounded}" in summary
    np.testing.assert_array_equal(pooled_witnesses, witnesses)


def test_workers_setting_is_checked_and_auto_follows_threads_and_device():
    assert resolve_workers("auto", 8, "cuda") == 1
    assert resolve_workers("auto", 1, "cpu") == 1  # one chunk: nothing to share
    assert resolve_workers("auto", 8, "cpu") == min(torch.get_num_threads(), 8)
    assert resolve_workers(3, 8, "cpu") == 3
    for bad in (0, -1, 1.5, "many", True):
        with pytest.raises(ValueError, match=r"verify\.workers"):
            resolve_workers(bad, 8, "cpu")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux's")
def test_reach_processes_stop_when_verify_is_killed(tmp_path):
    script = (
        "import os, time\n"
        "from spvt_rl.verify.spv import reach_pool\n"
        "with reach_pool(2) as pool:\n"
        "    futures = [pool.submit(time.sleep, 120) for _ in range(2)]\n"
        "    time.sleep(0.5)\n"
        "    print(' '.join(str(p) for p in pool._processes), flush=True)\n"
        "    time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        parent.kill()  # SIGKILL: no cleanup runs in the parent
        parent.wait(timeout=10)
        deadline = time.monotonic() + 20
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in workers), "pool processes outlived their parent"
    finally:
        parent.kill()


def _alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, dead but not reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False
