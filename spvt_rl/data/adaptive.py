"""Adaptive training data (the paper's Algorithm 1): random states S_0 plus hard states S_A.

* S_0 is a fixed-size tensor of initial states drawn from the task's distribution (or from a
  finite training pool). Batches take a uniform sample of it without replacement.
* S_A is a TorchRL `TensorDictReplayBuffer` over a `LazyTensorStorage(capacity)` whose writer
  keeps the `capacity` states with the largest sampling score eta (a max-value writer whose
  ranks can be refreshed) and whose sampler draws the Efraimidis-Spirakis weighted sample
  without replacement with weights w = exp(alpha * eta).
* Warm-up fills S_A with the m% hardest states of each batch; a state that enters S_A leaves
  S_0 and is replaced by a fresh draw, so the two sets stay disjoint. After warm-up a batch of
  size L holds floor(p L) states from S_A and the rest from S_0, and p moves by `p_step` per
  epoch against the performance target (loss above target -> smaller p).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.data import LazyTensorStorage, TensorDictMaxValueWriter, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

StateDraw = Callable[[int, torch.Generator], Tensor]


class EfraimidisSpirakisSampler(Sampler):
    """Weighted sampling without replacement (Efraimidis & Spirakis 2006).

    Every stored item i gets the key k_i = u_i^(1/w_i), u_i ~ U(0, 1), w_i = exp(alpha eta_i), and
    the `batch_size` items with the largest keys are returned (fewer when the storage holds
    fewer). The result has the law of `batch_size` successive draws without replacement, each
    with probability proportional to w among the items left. Keys are compared in log space:
    k_i is largest where log(-log u_i) - alpha eta_i is smallest, which is exact and finite for
    any eta (no exp overflow) and needs no normalisation of the weights.
    """

    requires_shared_state = False

    def __init__(
        self, rank_key: str = "eta", alpha: float = 1.0, generator: torch.Generator | None = None
    ) -> None:
        if not math.isfinite(alpha) or alpha < 0:
            raise ValueError(f"alpha must be a finite number >= 0, got {alpha}")
        self.rank_key = rank_key
        self.alpha = float(alpha)
        self._own_rng = generator

    @property
    def generator(self) -> torch.Generator | None:
        """The replay buffer's generator when it set one, else the sampler's own."""
        return self._rng if self._rng is not None else self._own_rng

    def keys_log_order(self, eta: Tensor) -> Tensor:
        """log(-log u) - alpha eta per item: ascending order = descending E-S key u^(1/w)."""
        u = torch.rand(eta.shape, generator=self.generator, dtype=torch.float64)
        return torch.log(-torch.log(u)) - self.alpha * eta.to(torch.float64).cpu()

    def sample(self, storage: Storage, batch_size: int) -> tuple[Tensor, dict]:
        n = len(storage)
        if n == 0:
            raise RuntimeError("cannot sample from an empty S_A buffer")
        eta = storage.get(torch.arange(n)).get(self.rank_key).reshape(n)
        if not torch.isfinite(eta).all():
            raise ValueError(f"S_A holds non-finite {self.rank_key!r} values")
        order = self.keys_log_order(eta)
        k = min(int(batch_size), n)
        index = torch.topk(order, k, largest=False).indices
        return index, {}

    def state_dict(self) -> dict[str, Any]:
        own = self._own_rng.get_state() if self._own_rng is not None else None
        return {"alpha": self.alpha, "rank_key": self.rank_key, "rng": own}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.alpha = float(state_dict["alpha"])
        self.rank_key = state_dict["rank_key"]
        if state_dict.get("rng") is not None:
            if self._own_rng is None:
                self._own_rng = torch.Generator()
            self._own_rng.set_state(state_dict["rng"])

    def _empty(self) -> None:
        return

    def dumps(self, path) -> None:
        raise NotImplementedError("use state_dict() to checkpoint the E-S sampler")

    def loads(self, path) -> None:
        raise NotImplementedError("use load_state_dict() to restore the E-S sampler")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(rank_key={self.rank_key!r}, alpha={self.alpha})"


class RefreshableMaxValueWriter(TensorDictMaxValueWriter):
    """`TensorDictMaxValueWriter` whose ranks can be refreshed, and that checkpoints.

    The parent keeps a min-heap of (rank, storage index) and evicts its minimum when a better
    item arrives. When the rank of a stored item changes (its eta is recomputed after a
    training step) the heap must change with it, or the writer would evict by stale ranks:
    `update_ranks` rewrites the heap entries and re-heapifies.
    """

    def update_ranks(self, index: Tensor, values: Tensor) -> None:
        """Set the rank of the stored items `index` to `values` (both [n])."""
        index = index.reshape(-1).tolist()
        values = values.detach().reshape(-1).tolist()
        if len(index) != len(values):
            raise ValueError(f"{len(index)} indices but {len(values)} rank values")
        ranks = {i: r for r, i in self._current_top_values}
        for i, v in zip(index, values):
            if i not in ranks:
                raise KeyError(f"storage index {i} is not held by the writer")
            if not math.isfinite(v):
                raise ValueError(f"rank for storage index {i} is not finite: {v}")
            ranks[i] = v
        self._current_top_values = [(r, i) for i, r in ranks.items()]
        heapq.heapify(self._current_top_values)

    def ranks(self) -> tuple[Tensor, Tensor]:
        """(storage indices, ranks) the writer currently tracks."""
        if not self._current_top_values:
            return torch.zeros(0, dtype=torch.long), torch.zeros(0)
        r, i = zip(*self._current_top_values)
        return torch.tensor(i, dtype=torch.long), torch.tensor(r, dtype=torch.float64)

    def state_dict(self) -> dict[str, Any]:
        idx, rank = self.ranks()
        return {
            "cursor": int(self._cursor),
            "write_count": int(self._write_count),
            "index": idx,
            "rank": rank,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._cursor = int(state_dict["cursor"])
        self._write_count = int(state_dict["write_count"])
        pairs = zip(state_dict["rank"].tolist(), state_dict["index"].tolist())
        self._current_top_values = [(float(r), int(i)) for r, i in pairs]
        heapq.heapify(self._current_top_values)


def make_hard_buffer(
    capacity: int, alpha: float, generator: torch.Generator, rank_key: str = "eta"
) -> TensorDictReplayBuffer:
    """S_A: top-`capacity` states by `rank_key`, sampled by Efraimidis-Spirakis."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(capacity)),
        writer=RefreshableMaxValueWriter(rank_key=rank_key),
        sampler=EfraimidisSpirakisSampler(rank_key=rank_key, alpha=alpha),
        generator=generator,
    )


@dataclass
class PTarget:
    """The p update rule: p moves by `step` per epoch against the performance target."""

    target: float
    step: float = 0.05
    low: float = 0.0
    high: float = 0.9

    def update(self, p: float, perf_loss: float) -> float:
        if not math.isfinite(perf_loss):
            raise ValueError(f"performance loss is not finite: {perf_loss}")
        p = p - self.step if perf_loss > self.target else p + self.step
        return float(min(self.high, max(self.low, round(p, 10))))


class AdaptiveTrainingSet:
    """S_0 and S_A with Algorithm 1's batch construction; see the module docstring.

    Batches are TensorDicts with `state_key` [L, state_dim], `"source"` (0 = S_0, 1 = S_A) and
    `"slot"` (index into S_0 or into S_A's storage). After the loss, call `update(batch, eta)`
    with the per-sample sampling scores; call `end_epoch(perf_loss)` once per epoch.
    """

    def __init__(
        self,
        draw_states: StateDraw,
        s0_size: int,
        *,
        capacity: int = 4000,
        alpha: float = 1.0,
        p: float = 0.5,
        p_rule: PTarget | None = None,
        warmup_epochs: int = 1,
        hard_fraction: float = 0.1,
        generator: torch.Generator | None = None,
        state_key: str = "state",
        eta_key: str = "eta",
    ) -> None:
        if s0_size < 1 or capacity < 1:
            raise ValueError(f"s0_size and capacity must be >= 1, got {s0_size}, {capacity}")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        if not 0.0 <= hard_fraction <= 1.0:
            raise ValueError(f"hard_fraction (m) must lie in [0, 1], got {hard_fraction}")
        self.draw_states = draw_states
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.state_key = state_key
        self.eta_key = eta_key
        self.p = float(p)
        self.p_rule = p_rule
        self.warmup_epochs = int(warmup_epochs)
        self.hard_fraction = float(hard_fraction)
        self.epoch = 0
        self.s0 = self._draw(int(s0_size))
        self.hard = make_hard_buffer(capacity, alpha, self.generator, rank_key=eta_key)

    # ---- helpers -----------------------------------------------------------------------------
    def _draw(self, n: int) -> Tensor:
        states = self.draw_states(n, self.generator)
        if states.ndim != 2 or states.shape[0] != n:
            raise ValueError(f"draw_states({n}) returned shape {tuple(states.shape)}")
        if not torch.isfinite(states).all():
            raise ValueError("draw_states returned non-finite states")
        return states.detach().clone()

    @property
    def in_warmup(self) -> bool:
        return self.epoch < self.warmup_epochs

    @property
    def hard_size(self) -> int:
        return len(self.hard)

    def hard_states(self) -> Tensor:
        """All states currently in S_A, [len(S_A), state_dim]."""
        n = len(self.hard)
        if n == 0:
            return self.s0.new_zeros(0, self.s0.shape[1])
        return self.hard.storage.get(torch.arange(n)).get(self.state_key)

    # ---- Algorithm 1 -------------------------------------------------------------------------
    def sample(self, batch_size: int) -> TensorDict:
        """One training batch: floor(p L) states from S_A (E-S law), the rest uniform from S_0."""
        L = int(batch_size)
        n_hard = 0 if self.in_warmup else min(math.floor(self.p * L), len(self.hard))
        n0 = L - n_hard
        if n0 > self.s0.shape[0]:
            raise ValueError(f"batch needs {n0} states from S_0, which holds {self.s0.shape[0]}")
        slot0 = torch.randperm(self.s0.shape[0], generator=self.generator)[:n0]
        states = [self.s0[slot0]]
        sources = [torch.zeros(n0, dtype=torch.long)]
        slots = [slot0]
        if n_hard > 0:
            hard = self.hard.sample(n_hard)
            states.append(hard.get(self.state_key).to(self.s0.dtype))
            sources.append(torch.ones(n_hard, dtype=torch.long))
            slots.append(hard.get("index").reshape(-1).long())
        return TensorDict(
            {
                self.state_key: torch.cat(states),
                "source": torch.cat(sources),
                "slot": torch.cat(slots),
            },
            batch_size=[L],
        )

    def update(self, batch: TensorDict, eta: Tensor) -> int:
        """Refresh S_A's scores for its sampled items and move the hardest S_0 items into S_A.

        Returns the number of states that entered S_A.
        """
        eta = eta.detach().reshape(-1).cpu().to(torch.float64)
        if eta.shape[0] != batch.shape[0]:
            raise ValueError(f"{eta.shape[0]} eta values for a batch of {batch.shape[0]}")
        if not torch.isfinite(eta).all():
            raise ValueError("eta contains NaN or infinite values")
        source, slot = batch.get("source"), batch.get("slot")
        from_hard = source == 1
        if from_hard.any():
            idx = slot[from_hard]
            items = self.hard.storage.get(idx)
            items.set(self.eta_key, eta[from_hard].to(items.get(self.eta_key).dtype))
            self.hard.storage.set(idx, items, set_cursor=False)  # in place: length unchanged
            self.hard.writer.update_ranks(idx, eta[from_hard])
        from0 = ~from_hard
        n_offer = math.ceil(self.hard_fraction * int(from0.sum()))
        if n_offer == 0:
            return 0
        pos0 = torch.nonzero(from0).reshape(-1)
        hardest = pos0[torch.topk(eta[pos0], n_offer).indices]
        offer = TensorDict(
            {
                self.state_key: batch.get(self.state_key)[hardest].detach().to(self.s0.dtype),
                self.eta_key: eta[hardest].to(torch.float32),
            },
            batch_size=[n_offer],
        )
        written = self.hard.extend(offer).reshape(-1)
        moved = slot[hardest][written >= 0]
        if moved.numel():
            self.s0[moved] = self._draw(moved.numel())
        return int(moved.numel())

    def end_epoch(self, perf_loss: float | None = None) -> None:
        """Advance the epoch counter; outside warm-up move p against the performance target."""
        if self.p_rule is not None and perf_loss is not None and not self.in_warmup:
            self.p = self.p_rule.update(self.p, perf_loss)
        self.epoch += 1

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "s0": self.s0.clone(),
            "hard_states": self.hard_states().clone(),
            "hard_eta": self._hard_eta(),
            "writer": self.hard.writer.state_dict(),
            "p": self.p,
            "epoch": self.epoch,
            "rng": self.generator.get_state(),
        }

    def _hard_eta(self) -> Tensor:
        n = len(self.hard)
        if n == 0:
            return torch.zeros(0)
        return self.hard.storage.get(torch.arange(n)).get(self.eta_key).clone()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore S_0, S_A (storage contents, writer heap), p, epoch and the RNG."""
        if state["s0"].shape[1:] != self.s0.shape[1:]:
            raise ValueError(
                f"checkpointed S_0 has states of shape {tuple(state['s0'].shape[1:])}, "
                f"this task has {tuple(self.s0.shape[1:])}"
            )
        self.s0 = state["s0"].clone()
        self.hard.empty()
        n = state["hard_states"].shape[0]
        if n:
            items = TensorDict(
                {self.state_key: state["hard_states"], self.eta_key: state["hard_eta"]},
                batch_size=[n],
            )
            # write the rows back at their own slots; the writer's heap is restored below
            self.hard.storage.set(torch.arange(n), items)
        self.hard.writer.load_state_dict(state["writer"])
        self.p = float(state["p"])
        self.epoch = int(state["epoch"])
        self.generator.set_state(state["rng"])


def exact_inclusion_probabilities(weights: Tensor, k: int) -> Tensor:
    """P(item i among k successive weighted draws without replacement), by enumeration.

    Exponential in k; for tests and small sanity checks only.
    """
    w = weights.to(torch.float64)
    n = w.numel()
    probs = torch.zeros(n, dtype=torch.float64)

    def recurse(chosen: list[int], prob: float) -> None:
        if len(chosen) == k:
            for i in chosen:
                probs[i] += prob
            return
        left = [i for i in range(n) if i not in chosen]
        total = float(w[left].sum())
        for i in left:
            recurse([*chosen, i], prob * float(w[i]) / total)

    recurse([], 1.0)
    return probs
