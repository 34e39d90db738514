"""Multirun sweeps as the README writes them: no `hydra.sweep.dir` override, readable folders.

The sweeper resolves `hydra.sweep.dir` before any job runs, when Hydra's `${hydra:...}` resolver
has no HydraConfig yet; these tests resolve it in exactly that state (every entry point) and run a
real two-job sweep of the cheapest entry point in a temporary working directory.
"""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from spvt_rl.config import config_dir
from tests.conftest import REPO_ROOT

# every `python -m spvt_rl.<verb>` and the module whose `main` it runs
ENTRY_POINTS = {
    "collect": "spvt_rl.collect",
    "fit_generator": "spvt_rl.fit_generator",
    "invert": "spvt_rl.invert",
    "pretrain": "spvt_rl.pretrain",
    "train": "spvt_rl.train",
    "verify": "spvt_rl.verify.__main__",
    "evaluate": "spvt_rl.evaluate",
    "pipeline": "spvt_rl.pipeline",
    "compare": "spvt_rl.compare",
}
STAMP = r"\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}"


@pytest.mark.parametrize("verb", ENTRY_POINTS)
def test_sweep_dir_resolves_before_any_job(verb, monkeypatch, capsys):
    # the job name Hydra gives the entry point (its folder under outputs/ and multirun/)
    monkeypatch.setattr(sys, "argv", [verb, "--cfg", "hydra", "--package", "hydra.job"])
    try:
        importlib.import_module(ENTRY_POINTS[verb]).main()
    finally:  # leave Hydra as a fresh process has it
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None
    assert yaml.safe_load(capsys.readouterr().out)["name"] == verb
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3", job_name=verb):
        cfg = compose(
            config_name="config",
            overrides=["task=lane", "preset=smoke", "loss.lambda_safety=0.5", "adaptive.p=0.3"],
            return_hydra_config=True,
        )
    assert not HydraConfig.initialized()  # the sweeper's state when it makes the sweep folder
    sweep_dir = cfg.hydra.sweep.dir  # resolves on access
    assert re.fullmatch(rf"multirun/{verb}/{STAMP}", sweep_dir), sweep_dir


def test_readme_style_sweep_lands_in_readable_folders(tmp_path):
    """`python -m spvt_rl.collect -m ...`, run from a fresh folder without hydra.sweep.dir."""
    env = {
        **os.environ,
        "SPVT_HOME": str(tmp_path / "home"),
        "PYTHONPATH": str(REPO_ROOT),
        "OMP_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    args = ["-m", "task=lane", "preset=smoke", "data.n=2,3"]
    proc = subprocess.run(
        [sys.executable, "-m", "spvt_rl.collect", *args],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (tmp_path / "multirun" / "collect").iterdir()
    assert re.fullmatch(STAMP, sweep.name)
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert jobs == [
        "0_data.n=2,preset=smoke,task=lane",
        "1_data.n=3,preset=smoke,task=lane",
    ]
    for job, n in zip(jobs, ("2", "3")):
        assert (sweep / job / "collect.md").is_file()
        overrides = yaml.safe_load((sweep / job / ".hydra" / "overrides.yaml").read_text())
        assert f"data.n={n}" in overrides


def test_path_overrides_stay_out_of_job_folder_names():
    """A path value in a job folder's name would nest folders; those keys are excluded."""
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="config", return_hydra_config=True)
    excluded = set(cfg.hydra.job.config.override_dirname.exclude_keys)
    path_keys = {"home", "data.path", "train.init", "verify.generator", "verify.initial_states",
                 "verify.controllers", "controllers", "task.reference_dir"}  # fmt: skip
    assert path_keys <= excluded, sorted(path_keys - excluded)
