"""`python -m spvt_rl.verify` on the authors' CARLA models (small N and K; skips without them)."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from spvt_rl.artifacts.models import load_controllers, parse_controller_specs, resolve_image_eps
from spvt_rl.config import compose
from spvt_rl.tasks import make_task
from spvt_rl.verify.command import run
from spvt_rl.verify.report import CURVE_COLUMNS, read_curve_csv

pytestmark = pytest.mark.reference


def _cfg(ref_dir, *extra):
    base = ["task=carla_ref", f"task.reference_dir={ref_dir}", "preset=smoke"]
    return compose([*base, "verify.progress=false", "verify.threads=1", *extra])


def test_small_carla_run_writes_the_four_files(carla_reference_dir, tmp_path):
    cfg = _cfg(carla_reference_dir, "verify.n=50", "verify.k_max=10", "bounds=crown_ibp")
    results = run(cfg, tmp_path)
    for name in ("spv_steps.csv", "spv_curve.csv", "spv_curve.png", "summary.md"):
        assert (tmp_path / name).is_file(), name
    with (tmp_path / "spv_steps.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["anchor"] and len(rows) == 51
    steps = [int(r[0]) for r in rows[1:]]
    assert all(-1 <= s <= 10 for s in steps)
    assert steps == results["anchor"].verified_steps.tolist()
    with (tmp_path / "spv_curve.csv").open() as fh:
        assert tuple(next(csv.reader(fh))) == CURVE_COLUMNS
    curve = read_curve_csv(tmp_path / "spv_curve.csv")
    assert [r["k"] for r in curve] == list(range(11))
    for r in curve:
        frac = sum(s >= r["k"] for s in steps) / 50
        assert r["verified_fraction"] == pytest.approx(frac, abs=1e-6)
        assert r["hoeffding_lb"] <= r["clopper_pearson_lb"] + 1e-9 <= frac + 1e-9
        assert r["verified_fraction"] + r["falsified_fraction"] <= 1.0 + 1e-9
    # the authors' anchor verifies most of their states for 5 steps (paper: near 1 at small K)
    assert curve[5]["verified_fraction"] > 0.5
    summary = (tmp_path / "summary.md").read_text()
    assert "| anchor | 5 |" in summary and "| anchor | 10 |" in summary and "wall time" in summary


def test_coupled_step_switch_reaches_the_summary(carla_reference_dir, tmp_path):
    common = ("verify.n=12", "verify.k_max=8", "bounds=crown", "verify.falsify.enabled=false")
    steps = {}
    for flag, label in (("true", "coupled"), ("false", "interval")):
        out = tmp_path / flag
        results = run(_cfg(carla_reference_dir, *common, f"verify.coupled_step={flag}"), out)
        assert f"- step bounds: {label}" in (out / "summary.md").read_text()
        steps[flag] = results["anchor"].verified_steps
    assert (steps["true"] >= steps["false"]).all()  # same states: never fewer verified steps


def test_state_splitting_reaches_reach_and_the_summary(carla_reference_dir, tmp_path):
    common = ("verify.n=12", "verify.k_max=6", "bounds=crown", "verify.falsify.enabled=true")
    plain = run(_cfg(carla_reference_dir, *common), tmp_path / "plain")
    assert "- state splitting: none" in (tmp_path / "plain" / "summary.md").read_text()
    out = tmp_path / "split"
    split = run(
        _cfg(
            carla_reference_dir, *common, "verify.split_widths=[null,0.002]", "verify.max_pieces=8"
        ),
        out,
    )
    text = (out / "summary.md").read_text()
    assert "- state splitting: pieces at most (-, 0.002) wide, <= 8 per box and step" in text
    # the anchor's heading boxes blow up within a few steps: cutting them verifies more steps
    assert split["anchor"].verified_steps.sum() > plain["anchor"].verified_steps.sum()
    assert split["anchor"].boxes_bounded > plain["anchor"].boxes_bounded > 0
    assert f"boxes bounded by the reach: {split['anchor'].boxes_bounded}" in text
    with pytest.raises(ValueError, match="one entry per state variable"):
        run(_cfg(carla_reference_dir, *common, "verify.split_widths=[0.002]"), tmp_path / "bad")


def test_several_controllers_and_user_unit_states(carla_reference_dir, tmp_path):
    pid = carla_reference_dir / "pid_controller.pth"
    states_cm_deg = torch.tensor([[10.0, 1.0], [-40.0, -3.0], [60.0, 6.0], [0.0, 0.0]])
    path = tmp_path / "states.pt"
    torch.save(states_cm_deg, path)
    cfg = _cfg(
        carla_reference_dir,
        f"verify.initial_states={path}",
        "verify.k_max=6",
        "bounds=crown_ibp",
        f"verify.controllers=[anchor,authors:{pid},{pid}]",
    )
    out = tmp_path / "run"
    results = run(cfg, out)
    assert list(results) == ["anchor", "authors", "pid_controller"]
    with (out / "spv_steps.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["anchor", "authors", "pid_controller"] and len(rows) == 5
    assert all(r[0] == r[1] == r[2] for r in rows[1:])  # the same weights, loaded three ways
    assert int(rows[4][0]) == 6  # the centre of the lane is verified for the whole horizon


def test_a_one_letter_name_reads_as_a_drive_and_the_error_says_so(tmp_path):
    spec = f"d:{tmp_path}/c.pt"
    assert parse_controller_specs([spec]) == [("c", spec)]  # a path on drive d:
    cfg = compose(["task=lane"])
    with pytest.raises(FileNotFoundError, match=r"Windows drive letter.*dd:"):
        load_controllers(cfg, make_task(cfg.task), [spec], None)


def test_controller_specs_and_image_eps_errors(carla_reference_dir, tmp_path):
    assert parse_controller_specs([]) == [("anchor", None)]
    assert parse_controller_specs(["a=x/y.pt", "z/w.pt", "b2:u/v.pt"]) == [
        ("a", "x/y.pt"),
        ("w", "z/w.pt"),
        ("b2", "u/v.pt"),
    ]
    with pytest.raises(ValueError, match="name=path"):
        parse_controller_specs(["=x.pt"])
    with pytest.raises(ValueError, match="duplicate"):
        parse_controller_specs(["x/a.pt", "y/a.pt"])
    from spvt_rl.tasks.carla_ref import CarlaReferenceTask

    task = CarlaReferenceTask(carla_reference_dir)
    gen = task.pretrained_generator()
    assert resolve_image_eps(0.02, task, gen) == 0.02
    with pytest.raises(FileNotFoundError, match=r"assumption1\.json"):
        resolve_image_eps("auto", task, gen)
    gen.artifact_dir = tmp_path
    (tmp_path / "assumption1.json").write_text(json.dumps({"epsilon_linf": 0.125}))
    assert resolve_image_eps("auto", task, gen) == 0.125
    with pytest.raises(ValueError, match="number"):
        resolve_image_eps("lots", task, gen)
    with pytest.raises(FileNotFoundError, match="initial_states"):
        run(_cfg(carla_reference_dir, f"verify.initial_states={tmp_path / 'nope.pt'}"), tmp_path)
