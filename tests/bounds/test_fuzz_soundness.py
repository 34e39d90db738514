"""A seeded, CI-sized run of `tools/fuzz_soundness.py` (issue 13) finds no violation, and the
fuzzer is not vacuous: bounds or reach boxes moved inward by a rounding-level amount are caught
and their reproductions replay."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

TOOL = Path(__file__).resolve().parents[2] / "tools" / "fuzz_soundness.py"


def _load_tool():
    spec = importlib.util.spec_from_file_location("fuzz_soundness", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file runs
    spec.loader.exec_module(module)
    return module


fz = _load_tool()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_seeded_fuzz_run_finds_no_violation(tmp_path):
    report = fz.fuzz(seed=0, networks=20, loops=6, samples=300, out=tmp_path)
    text = fz.summary(report, 0.0)
    assert report.networks == 20 and report.loops == 6, text
    assert report.bound_runs == 20 * 8 and report.network_samples >= 20 * 290, text
    assert report.loop_trajectories > 0, text
    assert not report.errors, text
    assert not report.violations, text


def _inward(lo: torch.Tensor, hi: torch.Tensor, ulps: int) -> tuple[torch.Tensor, torch.Tensor]:
    for _ in range(ulps):
        lo = torch.nextafter(lo, torch.full_like(lo, torch.inf))
        hi = torch.nextafter(hi, torch.full_like(hi, -torch.inf))
    return lo, hi


def test_bounds_a_few_ulps_too_tight_are_caught_and_replay(tmp_path, monkeypatch, capsys):
    real = fz.compute_bounds

    def too_tight(*args, **kwargs):
        lb, ub, *rows = real(*args, **kwargs)
        return (*_inward(lb, ub, 4), *rows)

    monkeypatch.setattr(fz, "compute_bounds", too_tight)
    report = fz.fuzz(seed=5, networks=4, loops=0, samples=200, out=tmp_path)
    assert report.violations, "a bound moved inward by 4 ulps was not noticed"
    assert min(v.relative for v in report.violations) < 1e-14  # rounding level is resolved
    assert all(v.confirmed_by == "mpmath-256" for v in report.violations[:3])
    monkeypatch.setattr(fz, "compute_bounds", real)
    fz.replay(Path(report.violations[0].repro))
    assert "excess" in capsys.readouterr().out


def test_reach_boxes_a_little_too_tight_are_caught(tmp_path, monkeypatch):
    reach_module = importlib.import_module("spvt_rl.verify.reach")
    real = reach_module.reach

    def too_tight(*args, **kwargs):
        for stop in ("stop_when_decided", "stop_when_saturated"):  # keep every step's pieces
            kwargs.pop(stop, None)
        res = real(*args, **kwargs)
        shrink = 1e-9 * (res.upper - res.lower) + 1e-12 * res.upper.abs()
        lo = torch.cat([res.lower[:1], res.lower[1:] + shrink[1:]])
        hi = torch.cat([res.upper[:1], res.upper[1:] - shrink[1:]])
        return dataclasses.replace(res, lower=lo, upper=hi)

    monkeypatch.setattr(reach_module, "reach", too_tight)
    report = fz.fuzz(seed=2, networks=0, loops=3, samples=0, out=tmp_path)
    assert any(v.kind == "state" for v in report.violations), fz.summary(report, 0.0)


def test_split_pieces_a_little_too_tight_are_caught(tmp_path, monkeypatch):
    """Only the pieces move inward (the hull boxes stay): the union check must notice."""
    reach_module = importlib.import_module("spvt_rl.verify.reach")
    real = reach_module.reach
    split_loops = []

    def too_tight(*args, **kwargs):
        for stop in ("stop_when_decided", "stop_when_saturated"):  # keep every step's pieces
            kwargs.pop(stop, None)
        res = real(*args, **kwargs)
        if res.pieces is None:
            return res
        split_loops.append(len(res.pieces))
        pieces = [res.pieces[0]]
        for lo, hi, owner in res.pieces[1:]:
            shrink = 1e-9 * (hi - lo) + 1e-12 * hi.abs()
            pieces.append((lo + shrink, hi - shrink, owner))
        return dataclasses.replace(res, pieces=pieces)

    monkeypatch.setattr(reach_module, "reach", too_tight)
    report = fz.fuzz(seed=11, networks=0, loops=12, samples=0, out=tmp_path)
    assert split_loops, "no fuzzed loop used state splitting"
    assert any(v.kind == "state" for v in report.violations), fz.summary(report, 0.0)
