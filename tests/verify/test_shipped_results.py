"""The checkpoints shipped in `results/` load with today's code and still carry their claim, on a
small sample of the commands in `results/README.md`: SPVT verifies at least what its anchor
does, its certificate sits above the dynamics-only line, and no verified state is falsified."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spvt_rl.config import compose
from spvt_rl.verify.command import run

RESULTS = Path(__file__).resolve().parents[2] / "results"

# task, verify.n, verify.k_max: where the shipped pair differs (lane K = 10, taxi K = 50 to 70,
# minicity K = 8 to 15)
CASES = [("lane", 40, 12), ("taxi", 24, 60), ("minicity", 60, 14)]


@pytest.mark.parametrize(("task", "n", "k_max"), CASES, ids=[c[0] for c in CASES])
def test_the_shipped_pair_reverifies(task, n, k_max, tmp_path, spvt_home):
    models = RESULTS / task
    specs = f"[anchor:{models / 'anchor.pt'},spvt:{models / 'spvt.pt'}]"
    overrides = [f"task={task}", f"verify.generator={models / 'generator.pt'}"]
    _check_reverified(overrides, specs, n, k_max, tmp_path, spvt_home)


@pytest.mark.reference
def test_the_shipped_carla_controller_reverifies(carla_reference_dir, tmp_path, spvt_home):
    """results/carla_ref/spvt.pt against the authors' anchor, on states its training held out
    of the authors' pool (K = 12 to 16 is where the two differ)."""
    specs = f"[anchor,spvt:{RESULTS / 'carla_ref' / 'spvt.pt'}]"
    overrides = [
        "task=carla_ref", f"task.reference_dir={carla_reference_dir}",
        "verify.initial_states=heldout",
    ]  # fmt: skip
    _check_reverified(overrides, specs, 24, 16, tmp_path, spvt_home)


def _check_reverified(overrides, specs, n, k_max, tmp_path, spvt_home) -> None:
    cfg = compose(
        [
            *overrides, f"verify.controllers={specs}", f"verify.n={n}",
            f"verify.k_max={k_max}", "verify.progress=false", "verify.threads=1",
            "verify.workers=1",
        ]
    )  # fmt: skip
    results = run(cfg, tmp_path)
    assert not spvt_home.exists() or not any(spvt_home.rglob("*.pt"))  # nothing trained
    anchor, spvt = results["anchor"], results["spvt"]
    for name, result in results.items():
        unsafe = np.asarray(result.first_unsafe)
        falsified = unsafe >= 0
        # a state shown unsafe at step t cannot be verified for t steps or more
        assert (np.asarray(result.verified_steps)[falsified] < unsafe[falsified]).all(), name
    assert not np.asarray(spvt.first_unsafe >= 0).any()  # SPVT: no witness on these states
    sum_steps = {
        name: int(np.clip(r.verified_steps, 0, k_max).sum()) for name, r in results.items()
    }
    assert sum_steps["spvt"] > sum_steps["anchor"]  # SPVT verifies longer on the same states
    above = spvt.vacuity(k_max)
    assert above is not None and not above.vacuous
    assert anchor.vacuity(k_max) is not None and not anchor.vacuity(k_max).vacuous
