"""The pipeline report's SPV table, written from a verify folder alone (cheap, no stages run)."""

from __future__ import annotations

import numpy as np

from spvt_rl.config import compose
from spvt_rl.reports.pipeline import REPORT_FILE, RunFacts, write_report
from spvt_rl.tasks import make_task
from spvt_rl.verify.report import ControllerSPV, write_spv_report


def test_falsified_column_is_headed_as_a_lower_bound_on_the_unsafe_share(tmp_path):
    """A falsified fraction counts states shown unsafe by a concrete trajectory: a LOWER bound
    on the unsafe share (an upper bound on the safe one), as summary.md says; the report's
    heading said 'upper bound on unsafe'."""
    cfg = compose(["task=lane", "preset=smoke"])
    task = make_task(cfg.task)
    steps = np.array([10, 10, 3, -1])
    first_unsafe = np.array([-1, -1, 4, 0])
    results = {"anchor": ControllerSPV(steps, first_unsafe, {"reach": 0.0})}
    write_spv_report(tmp_path / "verify", results, 10, 0.05, {"task": task.name}, title="t")
    write_report(tmp_path, RunFacts.from_config(cfg), task, {}, 0.0, "test states", "camera")
    text = (tmp_path / REPORT_FILE).read_text()
    header = next(line for line in text.splitlines() if line.startswith("| controller | K |"))
    assert header.endswith("falsified fraction (lower bound on the unsafe share) |"), header
    assert "upper bound on unsafe" not in text
    row = next(line for line in text.splitlines() if line.startswith("| anchor | 5 |"))
    assert row.endswith("| 0.500 |")  # 2 of the 4 states falsified by step 5
