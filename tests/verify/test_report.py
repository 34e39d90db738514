"""The result files' layout and numbers for hand-made per-state results."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from spvt_rl.verify.report import CURVE_COLUMNS, ControllerSPV, read_curve_csv, write_spv_report


def test_report_files_layout_and_values(tmp_path):
    results = {
        "anchor": ControllerSPV(np.array([3, 1, -1, 3]), np.array([-1, -1, 0, -1]), {"reach": 1.0}),
        "spvt": ControllerSPV(np.array([3, 3, 2, 3]), np.array([-1, -1, 3, -1]), {"reach": 2.0}),
    }
    paths = write_spv_report(tmp_path, results, k_max=3, delta=0.05, settings={"N": 4})
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths.values())
    with paths["steps"].open() as fh:
        rows = list(csv.reader(fh))
    assert rows == [["anchor", "spvt"], ["3", "3"], ["1", "3"], ["-1", "2"], ["3", "3"]]
    with paths["curve"].open() as fh:
        assert tuple(next(csv.reader(fh))) == CURVE_COLUMNS
    curve = read_curve_csv(paths["curve"])
    anchor = [r for r in curve if r["controller"] == "anchor"]
    spvt = [r for r in curve if r["controller"] == "spvt"]
    assert [r["verified_fraction"] for r in anchor] == [0.75, 0.75, 0.5, 0.5]
    assert [r["falsified_fraction"] for r in anchor] == [0.25, 0.25, 0.25, 0.25]
    assert [r["falsified_fraction"] for r in spvt] == [0.0, 0.0, 0.0, 0.25]
    # Hoeffding radius for N = 4, delta = 0.05: sqrt(ln 40 / 8) = 0.679 -> 0.75 - 0.679
    assert anchor[0]["hoeffding_lb"] == pytest.approx(0.75 - 0.67905, abs=1e-4)
    summary = paths["summary"].read_text()
    assert "| spvt | 3 |" in summary and "reach 2.0" in summary and "DKW" in summary


def test_without_falsification_the_column_is_nan(tmp_path):
    results = {"a": ControllerSPV(np.array([2, 2]))}
    paths = write_spv_report(tmp_path, results, k_max=2, delta=0.1, settings={})
    assert all(np.isnan(r["falsified_fraction"]) for r in read_curve_csv(paths["curve"]))
