"""SPV statistics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats as sps

from spvt_rl.verify import stats


def test_verified_fraction_counts_samples_reaching_each_horizon():
    steps = torch.tensor([-1, 0, 2, 5, 5, 3])
    frac = stats.verified_fraction(steps, 5)
    # k=0: all but the unsafe start; k=1: counts >= 1 ... k=5: two of six
    assert np.allclose(frac, [5 / 6, 4 / 6, 4 / 6, 3 / 6, 2 / 6, 2 / 6])


def test_hoeffding_matches_theorem_2_by_hand():
    # N = 100, delta = 0.05: sqrt(ln(40) / 200) = sqrt(3.688879454 / 200) = 0.135810...
    assert stats.hoeffding_radius(100, 0.05) == pytest.approx(0.1358101, abs=1e-6)
    assert stats.hoeffding_lb(0.9, 100, 0.05) == pytest.approx(0.9 - 0.1358101, abs=1e-6)
    # N = 2000 (the paper's sample size): sqrt(ln(40) / 4000) = 0.0303682
    assert stats.hoeffding_lb(0.5, 2000) == pytest.approx(0.5 - 0.0303682, abs=1e-6)
    assert stats.hoeffding_lb(0.05, 100) == 0.0  # clipped, never negative


def test_clopper_pearson_closed_forms():
    # m = N: Beta(N, 1) has CDF x^N, so the bound is delta^(1/N).
    assert stats.clopper_pearson_lb(20, 20, 0.05) == pytest.approx(0.05 ** (1 / 20), rel=1e-9)
    # m = 1: Beta(1, N) has CDF 1 - (1 - x)^N, so the bound is 1 - (1 - delta)^(1/N).
    assert stats.clopper_pearson_lb(1, 10, 0.05) == pytest.approx(1 - 0.95**0.1, rel=1e-9)
    assert stats.clopper_pearson_lb(0, 10, 0.05) == 0.0


def test_clopper_pearson_is_the_exact_binomial_tail_and_beats_hoeffding():
    n, m, delta = 200, 170, 0.05
    p = float(stats.clopper_pearson_lb(m, n, delta))
    assert sps.binom.sf(m - 1, n, p) == pytest.approx(delta, rel=1e-6)  # P[Bin >= m] = delta
    assert p > stats.hoeffding_lb(m / n, n, delta)


def test_dkw_radius_by_hand_and_simultaneous_table():
    # sqrt(ln(20) / (2 * 2000)) = sqrt(2.995732 / 4000) = 0.0273666
    assert stats.dkw_radius(2000, 0.05) == pytest.approx(0.0273666, abs=1e-6)
    with pytest.raises(ValueError, match=r"delta <= 0\.5"):
        stats.dkw_radius(10, 0.7)
    table = stats.spv_table(np.array([3, 3, 1, 0]), 3, delta=0.05)
    assert list(table["k"]) == [0, 1, 2, 3]
    assert np.allclose(table["verified_fraction"], [1.0, 0.75, 0.5, 0.5])
    assert np.all(table["dkw_lb"] >= table["hoeffding_lb"])  # one-sided radius is smaller
    assert np.all(np.diff(table["clopper_pearson_lb"]) <= 0)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="delta"):
        stats.hoeffding_lb(0.5, 10, 1.5)
    with pytest.raises(ValueError, match="whole"):
        stats.verified_fraction(np.array([0.5, 1.0]), 2)
    with pytest.raises(ValueError, match="1-D"):
        stats.verified_fraction(np.zeros((2, 2)), 2)
    with pytest.raises(ValueError, match="successes"):
        stats.clopper_pearson_lb(11, 10)


def test_bounds_cover_the_truth_at_the_advertised_rate():
    """Coverage check: over many simulated datasets with known p the bounds fail <= delta."""
    rng = np.random.default_rng(0)
    n, p, delta, trials = 200, 0.8, 0.1, 4000
    m = rng.binomial(n, p, size=trials)
    for lb in (
        stats.hoeffding_lb(m / n, n, delta),
        stats.clopper_pearson_lb(m, n, delta),
        stats.dkw_lb(m / n, n, delta),
    ):
        miss = float(np.mean(lb > p))
        assert miss <= delta + 3 * math.sqrt(delta * (1 - delta) / trials)
