"""`python -m spvt_rl.compare` end to end at smoke sizes: every method trains from the same
anchor, one verify and one evaluate run compare them, and a multirun over seeds gives the
table with mean +- std. A method whose trainer refuses the task keeps a row with the reason."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

from tests.conftest import REPO_ROOT

METHODS = [
    "spvt", "sac_rcbf", "respo", "vsrl", "spvt_no_atd", "spvt_no_curriculum", "spvt_diffusion",
]  # fmt: skip


def _run(tmp_path, home, *args):
    env = {
        **os.environ,
        "SPVT_HOME": str(home),  # one cache per module: the second test reuses the stages
        "PYTHONPATH": str(REPO_ROOT),
        "OMP_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "spvt_rl.compare", *args, "task=lane", "preset=smoke",
         "train.threads=1", "compare.table_ks=[5,10]"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]


def _rows(job):
    with (job / "compare.csv").open() as fh:
        return {r["method"]: r for r in csv.DictReader(fh)}


def test_compare_runs_every_method_and_records_a_refusal(tmp_path, home):
    # a VSRL whose input budget is below lane's 128 pixels: the infeasible-method row
    _run(tmp_path, home, "hydra.run.dir=one",
         '+compare.methods.vsrl_small=["trainer=vsrl","trainer.max_input_dim=8"]',
         '+compare.methods.spvt_diffusion=["generator=diffusion","pretrain.latent_width_weight=0"]',
    )  # fmt: skip
    job = tmp_path / "one"
    rows = _rows(job)
    assert list(rows) == ["anchor", *METHODS[:-1], "vsrl_small", "spvt_diffusion"]
    for name in ["anchor", *METHODS]:
        row = rows[name]
        assert not row["failed"], (name, row["failed"])
        assert 0.0 <= float(row["hoeffding_K5"]) <= 1.0
        assert float(row["return_mean"]) > 0 and row["episodes"] == "4"
    assert "max_input_dim = 8" in rows["vsrl_small"]["failed"]
    assert rows["vsrl_small"]["return_mean"] == ""
    report = (job / "compare.md").read_text()
    assert "![SPV lower bounds](verify/spv_curve.png)" in report
    assert (job / "verify" / "spv_curve.png").is_file()
    assert (job / "evaluate" / "eval_returns.png").is_file()
    for name in METHODS[:-1]:
        assert f"| {name} |" in report
    # the diffusion ablation is certified under its own generator, on the same states
    assert "| spvt_diffusion (own generator) |" in report
    assert rows["spvt_diffusion"]["generator"] == "own"
    assert (job / "verify_spvt_diffusion" / "spv_curve.csv").is_file()
    assert "| vsrl_small | failed:" in report
    # the run's files re-tabulate at other horizons without re-running anything
    table = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / "compare_table.py"), str(job), "--ks", "3", "7"],
        capture_output=True, text=True, timeout=120, check=True,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    ).stdout  # fmt: skip
    assert "Hoeffding LB K=3 / 7" in table and "| spvt_diffusion (own generator) |" in table
    anchor_row = next(line for line in table.splitlines() if line.startswith("| anchor |"))
    assert f"{float(rows['anchor']['return_mean']):.2f}" in anchor_row


def test_a_multirun_over_seeds_adds_the_mean_and_std_table(tmp_path, home):
    _run(tmp_path, home, "-m", "seed=0,1", "compare.only=[spvt]")
    (sweep,) = (tmp_path / "multirun" / "compare").iterdir()
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 2 and all(list(_rows(job)) == ["anchor", "spvt"] for job in jobs)
    seeds = (sweep / "compare.md").read_text()
    assert "over 2 runs" in seeds and " +- " in seeds
