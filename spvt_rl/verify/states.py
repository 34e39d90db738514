"""The initial states SPV runs on: a user's file (task units) or the held-out split.

`split_initial_states` keeps training and verification apart: SPV states come from their own
seeded stream (`train.spv_seed`) or, for tasks whose initial distribution is a finite pool
(carla_ref), from a held-out part of the pool that training never draws from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from spvt_rl.models.checkpoint import read_torch_file
from spvt_rl.runtime import derived_seed, make_generator
from spvt_rl.tasks.base import Task

StateDraw = Callable[[int, torch.Generator], Tensor]


def load_initial_states(path: str | Path, task: Task) -> Tensor:
    """A `.pt` tensor [N, state_dim] in the task's user units -> SI states; refused when not
    finite or outside the support of the task's initial distribution (when it has one)."""
    path = Path(path)
    states = read_torch_file(path, "verify.initial_states file (a tensor [N, state_dim])")
    if not isinstance(states, Tensor) or states.ndim != 2 or states.shape[1] != task.state_dim:
        got = list(states.shape) if isinstance(states, Tensor) else type(states).__name__
        raise ValueError(
            f"verify.initial_states {path} must hold a tensor [N, {task.state_dim}] "
            f"({', '.join(task.state_names)}) in the task's units, got {got}"
        )
    if not states.is_floating_point() or not torch.isfinite(states).all():
        bad = (~torch.isfinite(states)).any(dim=1).nonzero().flatten()[:5].tolist()
        raise ValueError(
            f"verify.initial_states {path} must be finite floating-point values "
            f"({states.dtype}; non-finite rows {bad})"
        )
    si = task.from_user_units(states)
    _check_initial_range(si, task, path)
    return si


def _check_initial_range(states: Tensor, task: Task, path: Path) -> None:
    """Refuse states outside the task's initial-state box (units round-trip slack: 1e-6 of
    the box width): the SPV bound holds for draws from the initial distribution only."""
    box = task.initial_state_bounds()
    if box is None:
        return
    lo, hi = (b.to(torch.float64) for b in box)
    x = states.to(torch.float64)
    slack = 1e-6 * (hi - lo) + 1e-12
    outside = ((x < lo - slack) | (x > hi + slack)).any(dim=1)
    if bool(outside.any()):
        rows = outside.nonzero().flatten()
        first = int(rows[0])
        lo_u = task.to_user_units(lo[None].to(states.dtype))[0].tolist()
        hi_u = task.to_user_units(hi[None].to(states.dtype))[0].tolist()
        value = task.to_user_units(states[first : first + 1])[0].tolist()
        ranges = ", ".join(
            f"{n} in [{a:.6g}, {b:.6g}]" for n, a, b in zip(task.state_names, lo_u, hi_u)
        )
        raise ValueError(
            f"verify.initial_states {path}: {len(rows)} of {len(states)} states lie outside the "
            f"initial distribution of task {task.name!r} ({ranges}, the task's units); row "
            f"{first} is {[round(v, 6) for v in value]}. The SPV lower bound is about states "
            "drawn from that distribution: pass states inside it (or widen the task's range)"
        )


#: `verify.initial_states` value: the states that training holds out of a finite pool
HELDOUT = "heldout"


@dataclass(frozen=True)
class StateSelection:
    """Which initial states SPV runs on: `n` (verify.n), `initial_states` (a .pt file,
    `HELDOUT` or None), `seed` (verify.seed: the verify command's own draws), `spv_seed` and
    `holdout` (train.spv_seed, train.holdout: the stream and the pool part kept from training)."""

    n: int
    initial_states: str | None = None
    seed: int = 0
    spv_seed: int = 0
    holdout: int = 0

    @classmethod
    def from_config(cls, cfg: Any) -> StateSelection:
        """From the validated run config (its `verify` and `train` sections)."""
        path = cfg.verify.get("initial_states")
        return cls(
            n=int(cfg.verify.n),
            initial_states=None if path is None else str(path),
            seed=int(cfg.verify.seed),
            spv_seed=int(cfg.train.spv_seed),
            holdout=int(cfg.train.get("holdout") or 0),
        )


def split_initial_states(selection: StateSelection, task: Task) -> tuple[StateDraw, Tensor, str]:
    """(training draw, SPV states [N, d], description). The two never share a state.

    `verify.initial_states`: a file of states (removed from a finite pool's training draws),
    or `heldout` / null: the first `verify.n` states held out of the task's finite pool
    (`train.spv_seed`, `train.holdout`), or for tasks without a pool seeded draws from their
    own stream (null only)."""
    n = selection.n
    if n < 1:
        raise ValueError(f"verify.n must be positive, got {n}")
    pool = getattr(task, "reference_states", None)
    user_states = selection.initial_states
    if user_states == HELDOUT:
        if pool is None:
            raise ValueError(
                f"verify.initial_states=heldout needs a task whose initial states are a finite "
                f"pool (carla_ref); task {task.name!r} draws them from a distribution: leave "
                "verify.initial_states unset (fresh seeded draws) or pass a .pt file"
            )
        user_states = None
    if user_states:
        spv = load_initial_states(user_states, task)
        if pool is not None:
            keep = ~_rows_in(pool, spv)
            return _pool_draw(pool[keep]), spv, f"{user_states} (removed from the training pool)"
        return task.sample_initial_states, spv, f"{user_states}"
    g = make_generator(derived_seed(selection.spv_seed, "spv-states"))
    if pool is not None:
        # hold out max(n, train.holdout) states, so that runs verified on fewer states still
        # never train on the states a full-size SPV (the first `holdout`) will use
        held = max(n, selection.holdout)
        if held >= pool.shape[0]:
            raise ValueError(f"holding out {held} states leaves none of the pool of {len(pool)}")
        perm = torch.randperm(pool.shape[0], generator=g)
        spv, train = pool[perm[:n]], pool[perm[held:]]
        text = (
            f"{n} of {held} states held out of the task's pool of {pool.shape[0]} (seed "
            f"{selection.spv_seed}); training draws from the other {train.shape[0]}"
        )
        return _pool_draw(train), spv, text
    spv = task.sample_initial_states(n, g)
    text = (
        f"{n} i.i.d. draws from the task's initial distribution (own stream, seed "
        f"{selection.spv_seed}); training states come from the training stream"
    )
    return task.sample_initial_states, spv, text


def _pool_draw(pool: Tensor) -> StateDraw:
    def draw(n: int, generator: torch.Generator) -> Tensor:
        return pool[torch.randint(0, pool.shape[0], (int(n),), generator=generator)].clone()

    return draw


def _rows_in(pool: Tensor, rows: Tensor) -> Tensor:
    """Bool [len(pool)]: pool row equals one of `rows`."""
    keys = {tuple(r) for r in rows.tolist()}
    return torch.tensor([tuple(r) in keys for r in pool.tolist()], dtype=torch.bool)


def verification_states(selection: StateSelection, task: Task) -> tuple[Tensor, str]:
    """(SI states [N, d], description) for `python -m spvt_rl.verify`: the file
    `verify.initial_states`, or with `heldout` the first `verify.n` of the states SPVT
    training holds out of the task's finite pool (`train.spv_seed`, `train.holdout`: what a
    train run verifies, so that a shipped controller is re-checked on states it never saw),
    else `verify.n` seeded draws (`verify.seed`)."""
    if selection.initial_states == HELDOUT:
        _, states, text = split_initial_states(selection, task)
        return states, text
    if selection.initial_states:
        return load_initial_states(selection.initial_states, task), selection.initial_states
    n = selection.n
    if n <= 0:
        raise ValueError(f"verify.n must be positive, got {n}")
    states = task.sample_initial_states(n, make_generator(selection.seed))
    return states, f"{n} i.i.d. draws from the task's initial distribution (seed {selection.seed})"
