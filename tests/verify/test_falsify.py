"""Falsification finds real unsafe trajectories; the verified/falsified soundness alarm fires."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.verify import spv
from spvt_rl.verify.falsify import (
    FalsifySettings,
    SoundnessError,
    check_disjoint,
    falsify,
    rollout,
)
from spvt_rl.workflows.verify import falsify_settings

F64 = torch.float64


def test_certain_violations_are_found_and_witnesses_replay(toy_task, toy_models):
    gen, ctrl = toy_models
    s0 = torch.tensor([[0.79, 0.1], [0.9, 0.0], [0.0, 0.0]], dtype=F64)
    res = falsify(gen, ctrl, toy_task, s0, 3, FalsifySettings(samples=4, pgd_steps=2), seed=0)
    # 0.79 + 0.25 sin(0.1) > 0.8 whatever the steering; 0.9 starts unsafe; the centre cannot
    # leave the lane in 3 steps (|d_3| <= 0.25 (tan30 * 0.1) * 3 < 0.05)
    assert res.first_unsafe.tolist() == [1, 0, -1]
    first, _ = rollout(gen, ctrl, toy_task, s0[:1], res.witnesses[:, :1])
    assert first.tolist() == [1]
    assert torch.isnan(res.witnesses[:, 2]).all()


def test_gradient_search_finds_what_random_sampling_misses(toy_task, steered_models):
    gen, ctrl = steered_models
    s0 = torch.tensor([[0.55, 0.0], [-0.55, 0.0]], dtype=F64)
    lucky = falsify(gen, ctrl, toy_task, s0, 10, FalsifySettings(samples=1, pgd_steps=0), seed=3)
    searched = falsify(gen, ctrl, toy_task, s0, 10, FalsifySettings(samples=1, pgd_steps=6), seed=3)
    assert (lucky.first_unsafe < 0).all()
    assert (searched.first_unsafe > 0).all()
    # the witness is a concrete unsafe trajectory with every z inside the latent box
    w = searched.witnesses
    assert w.abs().max() <= toy_task.latent_bound
    first, margins = rollout(gen, ctrl, toy_task, s0, w)
    assert torch.equal(first, searched.first_unsafe)
    assert (margins.min(dim=0).values < 0).all()
    # refining only the half closest to failing still finds the edge state, skips the centre
    mixed = torch.tensor([[0.0, 0.0], [0.55, 0.0]], dtype=F64)
    half = falsify(
        gen, ctrl, toy_task, mixed, 10, FalsifySettings(samples=1, pgd_steps=6, pgd_fraction=0.5)
    )
    assert half.first_unsafe[0] < 0 < half.first_unsafe[1]


def test_search_dtype_witnesses_are_replayed_in_the_checking_dtype(toy_task, steered_models):
    gen, ctrl = steered_models
    s0 = torch.tensor([[0.55, 0.0]], dtype=F64)
    res = falsify(
        gen,
        ctrl,
        toy_task,
        s0,
        10,
        FalsifySettings(samples=2, pgd_steps=6, search_dtype=torch.float32),
    )
    assert res.witnesses.dtype == F64 and res.first_unsafe.item() > 0


def test_disjointness_check_fires_on_a_wrong_verification_result():
    verified = torch.tensor([10, 3, -1, 10])
    first_unsafe = torch.tensor([-1, 5, 0, 11])
    check_disjoint(verified, first_unsafe)  # consistent: nothing raised
    with pytest.raises(SoundnessError, match=r"state 1: verified 6 steps, unsafe at step 5"):
        check_disjoint(torch.tensor([10, 6, -1, 10]), first_unsafe)
    with pytest.raises(ValueError, match="shape"):
        check_disjoint(torch.tensor([1, 2]), torch.tensor([1]))


def test_run_spv_fails_loudly_when_verification_claims_a_falsified_state(
    toy_task, steered_models, monkeypatch, tmp_path
):
    """Feed the command a deliberately wrong verifier (every state 'verified' for all K): the
    falsifier's witnesses contradict it and run_spv raises after writing its files."""
    gen, ctrl = steered_models
    states = torch.tensor([[0.55, 0.0], [0.0, 0.0], [0.79, 0.1]], dtype=F64)
    K = 10

    def overclaiming(gen, ctrl, task, states, K, method, **_):
        return np.full(states.shape[0], K), np.full(states.shape[0], np.nan), 0

    monkeypatch.setattr(spv, "reach_counts", overclaiming)
    with pytest.raises(SoundnessError, match="SOUNDNESS BUG"):
        spv.run_spv(
            gen, {"broken": ctrl}, toy_task, states, K, "ibp", tmp_path, progress=False,
            falsification=FalsifySettings(samples=2, pgd_steps=6),
        )  # fmt: skip
    assert "SOUNDNESS BUG" in (tmp_path / "summary.md").read_text()


def test_safe_states_are_not_falsified(toy_task, steered_models):
    gen, ctrl = steered_models
    s0 = torch.tensor([[0.0, 0.0], [0.1, -math.radians(2)]], dtype=F64)
    res = falsify(gen, ctrl, toy_task, s0, 3, FalsifySettings(samples=8, pgd_steps=8))
    assert (res.first_unsafe < 0).all()


def test_the_configured_search_becomes_settings_or_none():
    cfg = compose(["task=lane", "preset=smoke", "verify.falsify.search_dtype=float64"])
    settings = falsify_settings(cfg.verify.falsify)
    assert settings.search_dtype == torch.float64
    assert settings.samples == cfg.verify.falsify.samples
    assert settings.chunk_size == cfg.verify.falsify.chunk_size
    off = compose(["task=lane", "preset=smoke", "verify.falsify.enabled=false"])
    assert falsify_settings(off.verify.falsify) is None
    with pytest.raises(ValueError, match="dtype"):
        falsify_settings(compose(["task=lane", "verify.falsify.search_dtype=half"]).verify.falsify)
