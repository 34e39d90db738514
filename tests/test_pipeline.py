"""The whole pipeline at preset=smoke: every stage runs and the report shows every section."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest

from spvt_rl.config import compose
from spvt_rl.pipeline import run
from spvt_rl.reports.pipeline import REPORT_FILE, STAGES
from tests.conftest import REPO_ROOT


@pytest.mark.slow
def test_smoke_pipeline_end_to_end(tmp_path, new_user):
    """The README's first command at preset=smoke, as a new user runs it: no SPVT_HOME, an
    empty home folder, from a fresh folder; the report lands where the README says."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "spvt_rl.pipeline", "task=lane", "preset=smoke"], cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)}, capture_output=True, text=True,
        timeout=1800,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    (out,) = (cwd / "outputs" / "pipeline" / "lane").iterdir()  # outputs/pipeline/lane/<date>
    assert (new_user / ".cache" / "spvt-rl" / "lane").is_dir()  # the default stage cache
    cfg = compose(["task=lane", "preset=smoke"])
    report = (out / REPORT_FILE).read_text()
    for stage in STAGES:
        assert f"| {stage} |" in report, stage
    for section in (
        "## Dataset",
        "## Generator: real vs generated",
        "## Assumption 1",
        "## Anchor and SPVT controllers",
        "## Empirical performance (true camera)",
        "## Semi-probabilistic verification",
        "## Run time per stage",
    ):
        assert section in report, section
    assert "### Does the certificate depend on the controller?" in report
    assert "dynamics-only verified fraction" in report and "**spvt**:" in report
    # every image the report links exists
    for line in report.splitlines():
        if line.startswith("!["):
            rel = line.split("(", 1)[1].rstrip(")")
            assert (out / rel).is_file(), rel
    # verification compared both controllers on the same saved states
    with (out / "verify" / "spv_steps.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["anchor", "spvt"]
    assert len(rows) - 1 == cfg.verify.n
    with (out / "evaluate" / "eval_returns.csv").open() as fh:
        assert next(csv.reader(fh)) == ["episode", "anchor", "spvt"]
    # a second run reuses every cached stage (no retraining) and gives the same SPV counts
    out2 = tmp_path / "run2"
    run(compose(["task=lane", "preset=smoke"]), out2)
    assert (out2 / "verify" / "spv_steps.csv").read_text() == (
        out / "verify" / "spv_steps.csv"
    ).read_text()
