"""Adaptive training data: the E-S sampler's law, the refreshable max-value writer, S_0/S_A."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict

from spvt_rl.data.adaptive import (
    AdaptiveTrainingSet,
    PTarget,
    exact_inclusion_probabilities,
    make_hard_buffer,
)


def _buffer_with(eta: torch.Tensor, alpha: float, seed: int = 0, capacity: int | None = None):
    rb = make_hard_buffer(capacity or eta.numel(), alpha, torch.Generator().manual_seed(seed))
    rb.extend(
        TensorDict(
            {"state": torch.arange(eta.numel()).float()[:, None], "eta": eta.float()},
            batch_size=[eta.numel()],
        )
    )
    return rb


def _inclusion_frequencies(rb, n: int, k: int, reps: int) -> torch.Tensor:
    counts = torch.zeros(n)
    for _ in range(reps):
        sample = rb.sample(k)
        ids = sample.get("state")[:, 0].long()
        assert ids.unique().numel() == k, "E-S sample must be without replacement"
        counts[ids] += 1
    return counts / reps


def test_exact_law_enumeration_matches_hand_computation():
    # n=3, k=1: plain proportional probabilities; n=3, k=2 for weights (1,1,2) by hand.
    w = torch.tensor([1.0, 1.0, 2.0])
    assert torch.allclose(exact_inclusion_probabilities(w, 1), w.double() / 4)
    # P(2 not drawn) = P(0 then 1) + P(1 then 0) = 1/4 * 1/3 * 2 = 1/6
    p = exact_inclusion_probabilities(w, 2)
    assert p[2].item() == pytest.approx(5 / 6)
    assert p[0].item() == pytest.approx((2 - 5 / 6) / 2)


@pytest.mark.parametrize("offset", [0.0, 500.0])
def test_sampler_inclusion_frequencies_follow_efraimidis_spirakis(offset):
    eta = torch.tensor([0.0, 0.5, 1.0, 2.0]) + offset  # a large offset must not overflow
    alpha, k, reps = 1.0, 2, 6000
    rb = _buffer_with(eta, alpha, seed=1)
    freq = _inclusion_frequencies(rb, 4, k, reps)
    exact = exact_inclusion_probabilities(torch.exp(alpha * (eta - offset)), k).float()
    # binomial standard error per item; 4.5 sigma makes a false alarm ~1e-5 per item
    tol = 4.5 * torch.sqrt(exact * (1 - exact) / reps)
    assert torch.all((freq - exact).abs() <= tol), (freq, exact, tol)
    # and the law is clearly not the naive "k * w / sum(w)" (which exceeds 1 for item 3)
    naive = (k * torch.exp(eta - offset) / torch.exp(eta - offset).sum()).clamp(max=1)
    assert (naive - exact).abs().max() > 3 * tol.max()


def test_sampler_returns_all_items_when_asked_for_more():
    rb = _buffer_with(torch.tensor([0.1, 0.2, 0.3]), alpha=2.0)
    ids = rb.sample(10).get("state")[:, 0].long()
    assert sorted(ids.tolist()) == [0, 1, 2]


def test_sampler_rejects_bad_alpha_and_nonfinite_eta():
    with pytest.raises(ValueError, match="alpha"):
        make_hard_buffer(4, -1.0, torch.Generator())
    rb = _buffer_with(torch.tensor([0.1, float("nan")]), alpha=1.0)
    with pytest.raises(ValueError, match="non-finite"):
        rb.sample(1)


def _stored(rb) -> dict[int, float]:
    n = len(rb)
    if n == 0:
        return {}
    items = rb.storage.get(torch.arange(n))
    return dict(zip(items.get("state")[:, 0].long().tolist(), items.get("eta").tolist()))


def test_writer_keeps_top_k_and_stays_in_sync_after_refreshes():
    g = torch.Generator().manual_seed(3)
    k = 8
    rb = make_hard_buffer(k, 1.0, torch.Generator().manual_seed(0))
    next_id = 0
    for round_ in range(30):
        eta = torch.rand(5, generator=g) * 3
        ids = torch.arange(next_id, next_id + 5).float()
        next_id += 5
        before = _stored(rb)
        rb.extend(TensorDict({"state": ids[:, None], "eta": eta}, batch_size=[5]))
        after = _stored(rb)
        # the kept set is exactly the top-k of (what was held) + (what was offered)
        pool = {**before, **dict(zip(ids.long().tolist(), eta.tolist()))}
        top = sorted(pool.values(), reverse=True)[:k]
        assert sorted(after.values(), reverse=True) == pytest.approx(top)
        # refresh the scores of a few stored items (as after a training step)
        n = len(rb)
        idx = torch.randperm(n, generator=g)[: max(1, n // 2)]
        new = torch.rand(idx.numel(), generator=g) * 3 * (round_ % 3)
        items = rb.storage.get(idx)
        items.set("eta", new)
        rb.storage.set(idx, items, set_cursor=False)
        rb.writer.update_ranks(idx, new)
        assert len(rb) == min(k, next_id)
        # writer heap == storage contents, slot by slot
        w_idx, w_rank = rb.writer.ranks()
        stored_eta = rb.storage.get(w_idx).get("eta").double()
        assert torch.allclose(w_rank, stored_eta, atol=1e-6)
        assert sorted(w_idx.tolist()) == list(range(len(rb)))


def test_writer_evicts_the_item_with_the_lowest_refreshed_score():
    rb = _buffer_with(torch.tensor([1.0, 2.0, 3.0]), alpha=1.0)
    # after refreshing, item 2 (eta 3 -> 0.5) is the weakest: a new 1.5 must evict it
    rb.storage.set(
        torch.tensor([2]),
        TensorDict({"state": torch.tensor([[2.0]]), "eta": torch.tensor([0.5])}, [1]),
        set_cursor=False,
    )
    rb.writer.update_ranks(torch.tensor([2]), torch.tensor([0.5]))
    rb.extend(TensorDict({"state": torch.tensor([[9.0]]), "eta": torch.tensor([1.5])}, [1]))
    assert set(_stored(rb)) == {0, 1, 9}


def _counter_draw():
    state = {"next": 0}

    def draw(n: int, generator: torch.Generator) -> torch.Tensor:
        ids = torch.arange(state["next"], state["next"] + n, dtype=torch.float32)
        state["next"] += n
        return torch.stack([ids, torch.rand(n, generator=generator)], dim=1)

    return draw


def _run_epochs(ats: AdaptiveTrainingSet, epochs: int, batches: int, batch_size: int):
    for _ in range(epochs):
        for _ in range(batches):
            batch = ats.sample(batch_size)
            eta = batch.get("state")[:, 1] * 2  # any per-state score
            ats.update(batch, eta)
        ats.end_epoch(perf_loss=0.0)


def test_s0_and_sa_stay_disjoint_and_s0_keeps_its_size():
    ats = AdaptiveTrainingSet(
        _counter_draw(),
        40,
        capacity=12,
        warmup_epochs=2,
        hard_fraction=0.25,
        generator=torch.Generator().manual_seed(0),
        p_rule=PTarget(target=1.0),
    )
    _run_epochs(ats, epochs=5, batches=4, batch_size=16)
    s0_ids = ats.s0[:, 0].long()
    sa_ids = ats.hard_states()[:, 0].long()
    assert ats.s0.shape == (40, 2)
    assert len(ats.hard) == 12
    assert s0_ids.unique().numel() == 40
    assert set(s0_ids.tolist()).isdisjoint(sa_ids.tolist())


def test_batches_take_floor_pl_from_sa_after_warmup_and_p_moves_against_target():
    ats = AdaptiveTrainingSet(
        _counter_draw(),
        50,
        capacity=20,
        p=0.5,
        warmup_epochs=1,
        hard_fraction=0.5,
        generator=torch.Generator().manual_seed(1),
        p_rule=PTarget(target=0.1, step=0.05, low=0.0, high=0.9),
    )
    assert (ats.sample(10).get("source") == 0).all()  # warm-up: all from S_0
    _run_epochs(ats, epochs=1, batches=4, batch_size=10)
    batch = ats.sample(10)
    assert int((batch.get("source") == 1).sum()) == math.floor(0.5 * 10)
    ats.end_epoch(perf_loss=0.5)  # above target -> less weight on hard states
    assert ats.p == pytest.approx(0.45)
    ats.end_epoch(perf_loss=0.01)
    ats.end_epoch(perf_loss=0.01)
    assert ats.p == pytest.approx(0.55)


def test_state_dict_round_trip_reproduces_future_batches(tmp_path):
    def make():
        return AdaptiveTrainingSet(
            lambda n, g: torch.rand(n, 2, generator=g),
            30,
            capacity=8,
            warmup_epochs=1,
            hard_fraction=0.3,
            generator=torch.Generator().manual_seed(5),
            p_rule=PTarget(target=0.5),
        )

    a = make()
    _run_epochs(a, epochs=2, batches=3, batch_size=8)
    torch.save(a.state_dict(), tmp_path / "ats.pt")
    b = make()
    b.load_state_dict(torch.load(tmp_path / "ats.pt", weights_only=True))
    for _ in range(3):
        ba, bb = a.sample(8), b.sample(8)
        assert torch.equal(ba.get("state"), bb.get("state"))
        eta = ba.get("state").sum(1)
        a.update(ba, eta)
        b.update(bb, eta)
    assert torch.equal(a.s0, b.s0)
    assert torch.equal(a.hard_states(), b.hard_states())
    assert a.hard.writer.ranks()[0].tolist() == b.hard.writer.ranks()[0].tolist()


def test_update_rejects_bad_eta():
    ats = AdaptiveTrainingSet(lambda n, g: torch.rand(n, 2, generator=g), 10, capacity=4)
    batch = ats.sample(4)
    with pytest.raises(ValueError, match="eta"):
        ats.update(batch, torch.tensor([0.0, float("inf"), 0.0, 0.0]))
    with pytest.raises(ValueError, match="eta values"):
        ats.update(batch, torch.zeros(3))


def test_pairs_law_small_case():
    """The joint law of the unordered pair matches the sequential draws (chi-square)."""
    from scipy import stats

    eta = torch.tensor([0.0, 0.7, 1.4, 2.1])
    rb = _buffer_with(eta, alpha=1.0, seed=7)
    w = torch.exp(eta).double()
    pairs = list(itertools.combinations(range(4), 2))
    exact = []
    for i, j in pairs:
        pij = w[i] / w.sum() * w[j] / (w.sum() - w[i]) + w[j] / w.sum() * w[i] / (w.sum() - w[j])
        exact.append(float(pij))
    reps = 3000
    counts = {p: 0 for p in pairs}
    for _ in range(reps):
        ids = sorted(rb.sample(2).get("state")[:, 0].long().tolist())
        counts[tuple(ids)] += 1
    observed = [counts[p] for p in pairs]
    expected = [e * reps for e in exact]
    assert stats.chisquare(observed, expected).pvalue > 1e-4
