"""Curriculum over the safety horizon K (the paper's Section "Curriculum Learning").

Training first targets K_1-step verified safety and moves to K_2, ... K_n = K after a series of
epochs (1 <= K_1 < ... < K_n). The horizon is a pure function of the epoch (or PPO update), so
a resumed run is at the same curriculum position as the run it continues.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Curriculum:
    """K per epoch: `k_start` -> `k_end` in steps of `k_step` over the first `ramp_fraction`.

    The stages start at evenly spaced epochs in [0, ramp_fraction * total) and the final K holds
    from then on. `schedule` (pairs (first_epoch, K), increasing) replaces the even spacing.
    `enabled=False` trains at `k_end` throughout (the ablation "without curriculum").
    """

    total: int
    k_start: int = 4
    k_end: int = 10
    k_step: int = 1
    ramp_fraction: float = 0.5
    enabled: bool = True
    schedule: tuple[tuple[int, int], ...] | None = None
    _stages: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.total < 1:
            raise ValueError(f"curriculum needs at least one epoch, got total={self.total}")
        if self.k_end < 2:
            raise ValueError(f"the final horizon K must be >= 2, got k_end={self.k_end}")
        object.__setattr__(self, "_stages", self._build())

    def _build(self) -> tuple[tuple[int, int], ...]:
        if not self.enabled:
            return ((0, int(self.k_end)),)
        if self.schedule is not None:
            stages = tuple((int(e), int(k)) for e, k in self.schedule)
            if not stages or stages[0][0] != 0:
                raise ValueError(f"curriculum schedule must start at epoch 0: {stages}")
            for (e0, k0), (e1, k1) in itertools.pairwise(stages):
                if not (e1 > e0 and k1 > k0):
                    raise ValueError(f"curriculum schedule must increase in epoch and K: {stages}")
            if stages[0][1] < 2:
                raise ValueError(
                    f"every horizon must be >= 2 (the loss divides by K - 1): {stages}"
                )
            return stages
        if not (2 <= self.k_start <= self.k_end) or self.k_step < 1:
            raise ValueError(
                f"need 2 <= k_start <= k_end and k_step >= 1, got "
                f"{self.k_start}, {self.k_end}, {self.k_step}"
            )
        if not 0.0 <= self.ramp_fraction <= 1.0:
            raise ValueError(f"ramp_fraction must lie in [0, 1], got {self.ramp_fraction}")
        ks = list(range(self.k_start, self.k_end + 1, self.k_step))
        if ks[-1] != self.k_end:
            ks.append(self.k_end)
        if len(ks) == 1:
            return ((0, ks[0]),)
        # the final K starts at the end of the ramp (an epoch that is actually trained)
        ramp = self.ramp_fraction * (self.total - 1)
        # more horizons than ramp epochs: evenly spaced ones, so K rises over the whole ramp
        # (4 -> 40 in 8 epochs: 4, 13, 22, 31, 40) instead of one per epoch and a jump at the end
        n_stages = min(len(ks), max(2, round(ramp) + 1))
        if n_stages < len(ks):
            ks = [ks[round(j * (len(ks) - 1) / (n_stages - 1))] for j in range(n_stages)]
        stages: list[tuple[int, int]] = []
        for i, k in enumerate(ks):
            start = round(i * ramp / (len(ks) - 1))
            if stages:
                start = max(start, stages[-1][0] + 1)
            if start >= self.total:  # too few epochs: end on the final K, skip what is left
                stages[-1] = (stages[-1][0], ks[-1])
                break
            stages.append((start, k))
        return tuple(stages)

    @property
    def stages(self) -> tuple[tuple[int, int], ...]:
        """(first epoch, K) pairs."""
        return self._stages

    @property
    def final_k(self) -> int:
        return self._stages[-1][1]

    def k_at(self, epoch: int) -> int:
        """The horizon trained at `epoch` (0-based)."""
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        k = self._stages[0][1]
        for start, stage_k in self._stages:
            if epoch >= start:
                k = stage_k
        return k

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], total: int) -> Curriculum:
        """From the `curriculum` config section (keys as the dataclass fields)."""
        schedule: Sequence[Sequence[int]] | None = cfg.get("schedule")
        return cls(
            total=int(total),
            k_start=int(cfg.get("k_start", 4)),
            k_end=int(cfg.get("k_end", 10)),
            k_step=int(cfg.get("k_step", 1)),
            ramp_fraction=float(cfg.get("ramp_fraction", 0.5)),
            enabled=bool(cfg.get("enabled", True)),
            schedule=None if schedule is None else tuple(tuple(x) for x in schedule),
        )
