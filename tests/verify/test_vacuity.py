"""The dynamics-only line and the action widths: sound, below every controller, and reported."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from spvt_rl.config import compose
from spvt_rl.models.controller import MLPController
from spvt_rl.verify.dynamics_only import dynamics_only_reach
from spvt_rl.verify.reach import reach
from spvt_rl.verify.report import SUMMARY_JSON, ControllerSPV, read_curve_csv, write_spv_report
from spvt_rl.verify.spv import reach_counts, run_spv
from spvt_rl.verify.vacuity import (
    VACUOUS_TEXT,
    action_widths,
    dynamics_only_steps,
    latent_samples,
    vacuity,
)
from spvt_rl.workflows.verify import spv_options

F64 = torch.float64
SPLIT = [0.05, 0.004]  # (d, psi) pieces for the toy lane task


def _states(task, n, seed=0):
    return task.sample_initial_states(n, torch.Generator().manual_seed(seed)).to(F64)


def constant_controller(task, value: float = 0.3) -> MLPController:
    """An image-blind controller: zero weights, so its output is tanh(value) for every image."""
    ctrl = MLPController(task.image_shape, task.action_dim, hidden=())
    with torch.no_grad():
        ctrl.network[0].weight.zero_()
        ctrl.network[0].bias.fill_(value)
    return ctrl.to(F64).eval()


def bang_bang(steered_models):
    """Steering +-1 set by the latent alone, a = tanh(~1000 tanh(sum z)): the action bound over
    the latent box is the whole range [-1, 1], so the certificate is the dynamics-only one."""
    gen, ctrl = steered_models
    with torch.no_grad():
        ctrl.network[0].weight.fill_(1000.0 / 16)
    return gen, ctrl


@pytest.mark.parametrize("split", [None, SPLIT], ids=["unsplit", "split"])
def test_dynamics_only_boxes_contain_rollouts_with_any_action(toy_task, split):
    K, m = 12, 64
    centre = _states(toy_task, 6, seed=1)
    radius = torch.tensor([0.05, 0.01], dtype=F64)
    lo, hi = centre - radius, centre + radius
    result = dynamics_only_reach(toy_task, lo, hi, K, split_widths=split, max_pieces=8)
    g = torch.Generator().manual_seed(2)
    t = torch.rand(m, *lo.shape, generator=g, dtype=F64)
    t[: m // 4] = t[: m // 4].round()  # corners of the initial box
    s = (lo + t * (hi - lo)).reshape(-1, 2)
    last = (result.verified_steps + 1).clamp(max=K)  # the boxes that were computed
    for k in range(K + 1):
        s_k = s.view(m, *lo.shape)
        computed = k <= last
        inside = (s_k >= result.lower[k] - 1e-12) & (s_k <= result.upper[k] + 1e-12)
        assert inside.all(dim=2).all(dim=0)[computed].all(), f"step {k}"
        a = torch.rand(s.shape[0], 1, generator=g, dtype=F64) * 2 - 1
        a[: s.shape[0] // 2] = torch.sign(a[: s.shape[0] // 2])  # extreme steering too
        s = toy_task.step(s, a)
    # the states verified for K steps are those whose every box stayed safe
    assert (result.verified_steps >= 0).any() and (result.verified_steps < K).any()


@pytest.mark.parametrize("split", [None, SPLIT], ids=["unsplit", "split"])
def test_any_controller_verifies_at_least_the_dynamics_only_states(
    toy_task, toy_models, steered_models, split
):
    states = _states(toy_task, 60)
    K = 20
    options = {} if split is None else {"split_widths": split, "max_pieces": 8}
    dyn = dynamics_only_steps(toy_task, states, K, options)
    assert 0 < (dyn >= 10).mean() < 1  # a line that neither sits at 0 nor at 1
    gen, ctrl = toy_models
    for g, c in ((gen, ctrl), (gen, constant_controller(toy_task)), steered_models):
        steps = reach(g, c, toy_task, states, states, K, "crown", **options).verified_steps
        assert (steps.numpy() >= dyn).all()


def test_image_blind_controller_has_zero_width(toy_task, toy_models):
    gen, _ = toy_models
    states = _states(toy_task, 20)
    w = action_widths(gen, constant_controller(toy_task), toy_task, states, "crown")
    assert np.abs(w.crown).max() <= 1e-12 and np.abs(w.sampled).max() == 0.0
    summary = w.summary()
    assert summary["crown_width_median"] <= 1e-12 and summary["sampled_width_p90"] == 0.0


def test_bound_width_contains_the_sampled_width(toy_task, toy_models):
    gen, ctrl = toy_models
    states = _states(toy_task, 30)
    w = action_widths(gen, ctrl, toy_task, states, "crown", samples=32)
    assert (w.sampled > 0).all() and (w.sampled <= w.crown + 1e-12).all()
    z = latent_samples(toy_task, 32, 0, F64, torch.device("cpu"))
    # 2^3 corners fit in half of the samples: all of them are there, the rest lie in the box
    assert z.shape == (32, 3) and torch.unique(z[:8], dim=0).shape[0] == 8
    assert (z[:8].abs() == toy_task.latent_bound).all()
    assert (z.abs() <= toy_task.latent_bound).all()


def test_the_reach_step0_widths_are_the_standalone_bound(toy_task, toy_models):
    """run_spv reports the reach's own step-0 action boxes as CROWN's width: they are the
    bound pass on the point states, coupled rows or not, and states with no step 0 (an
    unsafe start) are bounded by action_widths itself."""
    gen, ctrl = toy_models
    states = _states(toy_task, 24)
    states[0, 0] = 10.0  # far off the lane: unsafe at the start, no step-0 box
    alone = action_widths(gen, ctrl, toy_task, states, "crown").crown
    for coupled in (True, False):
        steps, first, _ = reach_counts(
            gen, ctrl, toy_task, states, 6, "crown", chunk_size=10, progress=False,
            coupled=coupled,
        )  # fmt: skip
        assert steps[0] == -1 and np.isnan(first[0]) and not np.isnan(first[1:]).any()
        np.testing.assert_allclose(first[1:], alone[1:], rtol=0, atol=1e-12)
        reused = action_widths(gen, ctrl, toy_task, states, "crown", bounded=first).crown
        np.testing.assert_allclose(reused, alone, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="bounded widths must be"):
        action_widths(gen, ctrl, toy_task, states, "crown", bounded=first[:5])


def test_curve_column_and_summary_json_are_consistent(toy_task, toy_models, tmp_path):
    gen, ctrl = toy_models
    states = _states(toy_task, 40)
    K = 15
    controllers = {"toy": ctrl, "blind": constant_controller(toy_task)}
    results = run_spv(gen, controllers, toy_task, states, K, "crown", tmp_path, progress=False)
    dyn = dynamics_only_steps(toy_task, states, K)
    rows = read_curve_csv(tmp_path / "spv_curve.csv")
    for name in controllers:
        assert np.array_equal(results[name].dynamics_only_steps, dyn)
        mine = [r for r in rows if r["controller"] == name]
        assert [r["k"] for r in mine] == list(range(K + 1))
        for r in mine:
            frac = float(np.mean(dyn >= r["k"]))
            assert r["dynamics_only_fraction"] == pytest.approx(frac, abs=1e-6)
            assert r["dynamics_only_hoeffding_lb"] <= r["dynamics_only_fraction"]
            assert r["verified_fraction"] >= r["dynamics_only_fraction"] - 1e-9
    verdicts = json.loads((tmp_path / SUMMARY_JSON).read_text())
    assert verdicts["dynamics_only"]["verified_fraction"] == pytest.approx(
        [float(np.mean(dyn >= k)) for k in range(K + 1)]
    )
    for name in controllers:
        entry = verdicts["controllers"][name]
        assert entry["vacuous"] is False and entry["max_gain_over_dynamics_only"] > 0.1
        assert {"crown_width_median", "sampled_width_p90"} <= set(entry["action_width"])
    summary = (tmp_path / "summary.md").read_text()
    assert (
        "| verified | dynamics-only |" in summary and "dynamics-only verified fraction" in summary
    )
    assert VACUOUS_TEXT not in summary and "above the dynamics-only line" in summary


def test_vacuous_call_out_when_the_action_bound_is_the_whole_range(
    toy_task, steered_models, tmp_path
):
    gen, ctrl = bang_bang(steered_models)
    states = _states(toy_task, 40)
    results = run_spv(gen, {"bang": ctrl}, toy_task, states, 15, "crown", tmp_path, progress=False)
    r = results["bang"]
    assert np.array_equal(r.verified_steps, r.dynamics_only_steps)  # the same curve, exactly
    assert r.widths.summary()["crown_width_median"] == pytest.approx(2.0)
    summary = (tmp_path / "summary.md").read_text()
    assert f"**bang**: {VACUOUS_TEXT}" in summary
    assert json.loads((tmp_path / SUMMARY_JSON).read_text())["controllers"]["bang"]["vacuous"]


def test_vacuity_rule_and_report_text(tmp_path):
    dyn = np.array([3, 1, 1, 0])
    results = {
        "same": ControllerSPV(dyn.copy(), None, {}, dyn),
        "better": ControllerSPV(np.array([3, 3, 2, 0]), None, {}, dyn),
    }
    paths = write_spv_report(tmp_path, results, k_max=3, delta=0.05, settings={})
    text = paths["summary"].read_text()
    assert f"**same**: {VACUOUS_TEXT}" in text
    assert f"**better**: {VACUOUS_TEXT}" not in text
    # verified (1, .75, .75, .5) vs dynamics-only (1, .75, .25, .25): 0.5 at K = 2
    assert "**better**: informative: up to 0.500 above the dynamics-only line" in text
    assert "at K = 2)" in text
    assert vacuity([1.0, 0.5], [1.0, 0.49]).vacuous
    assert not vacuity([1.0, 0.5], [1.0, 0.48]).vacuous
    with pytest.raises(ValueError, match="one length"):
        vacuity([1.0], [1.0, 0.5])


def test_older_curve_files_read_with_nan_dynamics_only(tmp_path):
    path = tmp_path / "spv_curve.csv"
    path.write_text(
        "controller,k,verified_fraction,hoeffding_lb,clopper_pearson_lb,falsified_fraction\n"
        "a,0,1.0,0.8,0.9,0.0\n"
    )
    (row,) = read_curve_csv(path)
    assert row["verified_fraction"] == 1.0 and np.isnan(row["dynamics_only_fraction"])


def test_states_the_dynamics_decide_skip_the_controller_reach(toy_task, toy_models, tmp_path):
    """With `skip_decided` a state that the dynamics-only reach verifies for all K steps counts
    K without a controller reach; a state the run does not decide keeps its own reach count."""
    gen, ctrl = toy_models
    states = _states(toy_task, 40)
    K = 6
    dyn = dynamics_only_steps(toy_task, states, K)
    decided = dyn >= K
    assert 0 < decided.sum() < len(decided)  # the check needs both kinds of state
    full = run_spv(gen, {"toy": ctrl}, toy_task, states, K, "crown", skip_decided=False,
                   progress=False)["toy"]  # fmt: skip
    fast = run_spv(gen, {"toy": ctrl}, toy_task, states, K, "crown", tmp_path,
                   progress=False)["toy"]  # fmt: skip
    assert (fast.verified_steps[decided] == K).all()
    assert (fast.verified_steps >= full.verified_steps).all()
    short = fast.verified_steps < K  # never decided: the same reach, the same count
    assert np.array_equal(fast.verified_steps[short], full.verified_steps[short])
    summary = (tmp_path / "summary.md").read_text()
    assert f"{int(decided.sum())} of {len(decided)} verified for all K = {K} steps" in summary


def test_reach_stops_where_the_dynamics_decide(toy_task, toy_models):
    """`stop_when_decided`: a state whose box the dynamics alone keep safe to step K counts K
    and is bounded no further; no sampled closed loop from such a state leaves the safe set,
    and every state it does not decide gets the plain reach's count."""
    gen, ctrl = toy_models
    states = _states(toy_task, 40)
    K = 12
    full = reach(gen, ctrl, toy_task, states, states, K, "crown")
    fast = reach(gen, ctrl, toy_task, states, states, K, "crown", stop_when_decided=True)
    a, b = full.verified_steps.numpy(), fast.verified_steps.numpy()
    stopped = (fast.propagated[1:].sum(0) < K).numpy() & (b == K)
    assert stopped.any() and (b >= a).all() and np.array_equal(a[b < K], b[b < K])
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for _ in range(20):
            s = states.clone()
            for _ in range(K):
                z = toy_task.sample_latent(states.shape[0], g).to(F64)
                s = toy_task.step(s, ctrl(gen(z, toy_task.condition(s))))
                assert bool(toy_task.box_is_safe(s, s)[torch.as_tensor(b == K)].all())


def _saturated(result, tol=1e-6):
    """[K, B]: step k's action box is the whole range [-1, 1] (where it was bounded)."""
    full = (result.action_lower <= -1 + tol) & (result.action_upper >= 1 - tol)
    return full.all(dim=2) & result.propagated[1:]


def test_reach_counts_saturated_states_by_the_dynamics(toy_task, steered_models):
    """`stop_when_saturated`: where every action box is the whole range (bang-bang on z) the
    controller reach ends after its first bound pass with exactly the full reach's counts,
    which are the dynamics-only counts."""
    gen, ctrl = bang_bang(steered_models)
    states = _states(toy_task, 40)
    K = 15
    full = reach(gen, ctrl, toy_task, states, states, K, "crown")
    fast = reach(gen, ctrl, toy_task, states, states, K, "crown", stop_when_saturated=True)
    assert _saturated(full)[0].all()
    assert torch.equal(fast.verified_steps, full.verified_steps)
    dyn = dynamics_only_reach(toy_task, states, states, K).verified_steps
    assert torch.equal(fast.verified_steps, dyn)
    assert int(fast.propagated[2:].sum()) == 0 < int(full.propagated[2:].sum())


def test_saturated_stop_is_sound_and_never_counts_more(toy_task, steered_models):
    """Steering tanh(8 (sum z + 2 d)): its action box over the latent box is the whole range
    near the lane centre and narrower off it. Never more steps than the full reach, the same
    count where no action box saturated, and no sampled closed loop leaves the safe set
    within a state's count."""
    gen, ctrl = steered_models
    with torch.no_grad():
        ctrl.network[0].weight.fill_(8.0 / 16)
        gen.model[0].weight[:, 3] = 2.0  # every pixel: sum z + 2 d
    centre = _states(toy_task, 48, seed=3)
    radius = torch.tensor([0.02, 0.004], dtype=F64)
    lo, hi = centre - radius, centre + radius
    K = 14
    full = reach(gen, ctrl, toy_task, lo, hi, K, "crown")
    fast = reach(gen, ctrl, toy_task, lo, hi, K, "crown", stop_when_saturated=True)
    sat = _saturated(full).any(dim=0)
    assert 0 < int(sat.sum()) < len(sat)  # the check needs both kinds of state
    a, b = full.verified_steps, fast.verified_steps
    assert (b <= a).all() and torch.equal(a[~sat], b[~sat])
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for _ in range(16):
            s = lo + torch.rand(lo.shape, generator=g, dtype=F64) * (hi - lo)
            for k in range(K):
                z = toy_task.sample_latent(s.shape[0], g).to(F64)
                s = toy_task.step(s, ctrl(gen(z, toy_task.condition(s))))
                inside = b >= k + 1
                assert bool(toy_task.box_is_safe(s, s)[inside].all())


def test_saturated_stop_refuses_state_splitting(toy_task, toy_models):
    gen, ctrl = toy_models
    states = _states(toy_task, 4)
    with pytest.raises(ValueError, match="does not combine with state splitting"):
        reach(gen, ctrl, toy_task, states, states, 3, "crown", split_widths=SPLIT,
              stop_when_saturated=True)  # fmt: skip


def test_run_spv_skip_saturated_reports_it(toy_task, steered_models, tmp_path):
    gen, ctrl = bang_bang(steered_models)
    states = _states(toy_task, 24)
    r = run_spv(gen, {"bang": ctrl}, toy_task, states, 10, "crown", tmp_path, progress=False,
                skip_saturated=True)["bang"]  # fmt: skip
    assert np.array_equal(r.verified_steps, r.dynamics_only_steps)
    summary = (tmp_path / "summary.md").read_text()
    assert "saturated action boxes: the whole output range" in summary


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ([], True),  # null: on for box reach
        (["verify.split_widths=[null,0.003]"], False),  # null: off with splitting
        (["verify.skip_saturated=false"], False),
        (["verify.skip_saturated=true"], True),
    ],
)
def test_verify_skip_saturated_null_means_on_without_splitting(overrides, expected):
    cfg = compose(["task=carla_ref", *overrides])
    assert spv_options(cfg)[1]["skip_saturated"] is expected
