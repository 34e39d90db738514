"""Semi-probabilistic statistics: from verified-step counts of N i.i.d. initial states to lower
bounds on P_{s0 ~ D}[the closed loop is safe for K steps].

A sample's *verified-step count* is the largest k such that the reachable boxes of steps
0..k are all verified safe (capped at the horizon; -1 when the initial state itself is unsafe),
so the sample is verified for horizon k exactly when its count is >= k.

Bounds (each holds with probability >= 1 - delta over the draw of the N states):
  * `hoeffding_lb`: the paper's Theorem 2, frac - sqrt(log(2/delta) / (2N)), for one k;
  * `clopper_pearson_lb`: the exact one-sided binomial lower bound (never below Hoeffding's);
  * `dkw_lb`: frac - sqrt(log(1/delta) / (2N)) for ALL k at once (one-sided
    Dvoretzky-Kiefer-Wolfowitz with Massart's constant on the empirical distribution of the
    counts; needs delta <= 1/2). The paper's two-sided Hoeffding radius is the two-sided DKW radius,
    so Theorem 2's bound also holds for every k simultaneously; this one is the one-sided version.
All bounds are clipped to [0, 1].
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy import stats


def _check_delta(delta: float) -> float:
    delta = float(delta)
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    return delta


def _counts(steps) -> np.ndarray:
    if isinstance(steps, torch.Tensor):
        steps = steps.detach().cpu().numpy()
    steps = np.asarray(steps)
    if steps.ndim != 1 or steps.size == 0:
        raise ValueError(f"verified-step counts must be a non-empty 1-D array, got {steps.shape}")
    if not np.issubdtype(steps.dtype, np.integer):
        if not np.all(np.isfinite(steps)) or np.any(steps != np.round(steps)):
            raise ValueError("verified-step counts must be whole numbers")
        steps = steps.astype(np.int64)
    if np.any(steps < -1):
        raise ValueError("verified-step counts must be >= -1 (-1: unsafe initial state)")
    return steps


def verified_fraction(steps, k_max: int) -> np.ndarray:
    """Fraction of samples verified for horizon k, for k = 0..k_max ([k_max + 1])."""
    steps = _counts(steps)
    ks = np.arange(int(k_max) + 1)
    return (steps[None, :] >= ks[:, None]).mean(axis=1)


def hoeffding_radius(n: int, delta: float = 0.05) -> float:
    """sqrt(log(2/delta) / (2n)): Theorem 2's two-sided Hoeffding deviation."""
    return math.sqrt(math.log(2.0 / _check_delta(delta)) / (2.0 * int(n)))


def hoeffding_lb(fraction, n: int, delta: float = 0.05) -> np.ndarray:
    """Theorem 2: fraction - sqrt(log(2/delta)/(2n)), clipped to [0, 1]."""
    return np.clip(np.asarray(fraction, dtype=float) - hoeffding_radius(n, delta), 0.0, 1.0)


def clopper_pearson_lb(successes, n: int, delta: float = 0.05) -> np.ndarray:
    """Exact one-sided (1 - delta) lower confidence bound on a binomial proportion:
    the p with P[Bin(n, p) >= m] = delta, i.e. the delta-quantile of Beta(m, n - m + 1)."""
    delta = _check_delta(delta)
    m = np.asarray(successes, dtype=float)
    n = int(n)
    if np.any(m < 0) or np.any(m > n):
        raise ValueError(f"successes must lie in [0, {n}]")
    with np.errstate(invalid="ignore"):
        lb = stats.beta.ppf(delta, m, n - m + 1)
    return np.where(m > 0, lb, 0.0)


def dkw_radius(n: int, delta: float = 0.05) -> float:
    """sqrt(log(1/delta) / (2n)): one-sided DKW-Massart radius (valid for delta <= 1/2)."""
    delta = _check_delta(delta)
    if delta > 0.5:
        raise ValueError("the one-sided DKW-Massart bound needs delta <= 0.5")
    return math.sqrt(math.log(1.0 / delta) / (2.0 * int(n)))


def dkw_lb(fraction, n: int, delta: float = 0.05) -> np.ndarray:
    """fraction - sqrt(log(1/delta)/(2n)) for every k simultaneously, clipped to [0, 1]."""
    return np.clip(np.asarray(fraction, dtype=float) - dkw_radius(n, delta), 0.0, 1.0)


def spv_table(steps, k_max: int, delta: float = 0.05) -> dict[str, np.ndarray]:
    """Per-k columns: k, verified_fraction, hoeffding_lb, clopper_pearson_lb, dkw_lb."""
    steps = _counts(steps)
    n = steps.size
    frac = verified_fraction(steps, k_max)
    successes = np.round(frac * n)
    return {
        "k": np.arange(int(k_max) + 1),
        "verified_fraction": frac,
        "hoeffding_lb": hoeffding_lb(frac, n, delta),
        "clopper_pearson_lb": clopper_pearson_lb(successes, n, delta),
        "dkw_lb": dkw_lb(frac, n, delta),
    }
