"""Curriculum over the horizon K."""

from __future__ import annotations

import itertools

import pytest

from spvt_rl.config import compose
from spvt_rl.trainers.curriculum import Curriculum


def test_paper_curriculum_goes_from_4_to_10_and_then_holds():
    cur = Curriculum(total=100, k_start=4, k_end=10, ramp_fraction=0.5)
    ks = [cur.k_at(e) for e in range(100)]
    assert ks[0] == 4 and ks[-1] == 10
    assert sorted(set(ks)) == list(range(4, 11))
    assert all(b >= a for a, b in itertools.pairwise(ks))  # never decreases
    assert all(k == 10 for k in ks[50:])  # final horizon from the end of the ramp on


def test_off_trains_the_final_k_throughout():
    cur = Curriculum(total=7, k_start=4, k_end=10, enabled=False)
    assert {cur.k_at(e) for e in range(7)} == {10}


def test_short_runs_skip_stages_but_end_at_final_k():
    cur = Curriculum(total=2, k_start=4, k_end=10, ramp_fraction=1.0)
    assert cur.k_at(0) == 4 and cur.k_at(1) == 10 and cur.final_k == 10


def test_a_long_ramp_in_few_epochs_rises_evenly():
    cur = Curriculum(total=8, k_start=4, k_end=40, ramp_fraction=0.5)
    ks = [cur.k_at(e) for e in range(8)]
    assert ks == [4, 13, 22, 31, 40, 40, 40, 40]  # not 4, 5, ..., 10 and a jump to 40
    assert cur.final_k == 40


def test_explicit_schedule_and_bad_input():
    cur = Curriculum(total=10, schedule=((0, 3), (4, 6), (8, 12)))
    assert [cur.k_at(e) for e in (0, 3, 4, 7, 8, 9)] == [3, 3, 6, 6, 12, 12]
    with pytest.raises(ValueError, match="start at epoch 0"):
        Curriculum(total=10, schedule=((1, 3),))
    with pytest.raises(ValueError, match="increase"):
        Curriculum(total=10, schedule=((0, 5), (3, 4)))
    with pytest.raises(ValueError, match="k_start"):
        Curriculum(total=10, k_start=1)


def test_config_group_on_and_off():
    on = Curriculum.from_config(compose([]).curriculum, total=20)
    off = Curriculum.from_config(compose(["curriculum=off"]).curriculum, total=20)
    assert on.k_at(0) == 4 and on.final_k == 10
    assert {off.k_at(e) for e in range(20)} == {10}
