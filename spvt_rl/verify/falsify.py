"""Falsification: concrete unsafe closed-loop trajectories under the generator g.

For each initial state we look for a latent sequence z_0..z_{K-1} (one z per step, each in the
latent box) whose trajectory s_{t+1} = task.step(s_t, pi(g(z_t, condition(s_t)))) leaves the
safe set. Search: `samples` random sequences per state (half uniform in the box, half random
box corners, which drive the networks hardest), then `pgd_steps` projected signed-gradient steps
on the worst sequence, minimising the safety margins m_t = min_j (beta_j - |sigma_j(s_t)|) over
the horizon (`search_objective`). Whether a trajectory is unsafe is decided by `task.is_safe`.

A falsified state is certainly unsafe under g (its witness is a concrete trajectory), so the
falsified fraction upper-bounds the fraction that could ever be verified. The search may run in
a cheaper dtype; every witness is replayed in the checking dtype (float64 by default) and
counts only if it is unsafe there too.

`check_disjoint` is the soundness alarm: a state verified safe for horizon k and falsified at a
step <= k means a bound somewhere is not a bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from spvt_rl.tasks.base import Task

NOT_FALSIFIED = -1


class SoundnessError(RuntimeError):
    """A state was both verified safe and shown unsafe by a concrete trajectory."""


@dataclass(frozen=True)
class FalsifySettings:
    """How hard `falsify` searches (`conf/config.yaml: verify.falsify` sets the CLI's budget).

    `samples` random latent sequences per state, then `pgd_steps` signed-gradient steps of
    `step_size` (a fraction of the latent bound) on the `pgd_fraction` of states whose sampled
    margins are smallest. `search_dtype` None: the states' dtype. `chunk_size`: states per
    search batch where a caller chunks them (None: the caller's own chunk size).
    """

    samples: int = 16
    pgd_steps: int = 10
    step_size: float = 0.25
    pgd_fraction: float = 1.0
    search_dtype: torch.dtype | None = None
    chunk_size: int | None = None


@dataclass
class FalsifyResult:
    """first_unsafe[i]: the earliest step t (0..K) at which a witness trajectory of state i is
    unsafe, or -1 (NOT_FALSIFIED); witnesses [K, B, latent_dim] (NaN where not falsified)."""

    first_unsafe: Tensor
    witnesses: Tensor

    def falsified(self, k: int) -> Tensor:
        """Bool [B]: shown unsafe within horizon k."""
        return (self.first_unsafe >= 0) & (self.first_unsafe <= k)


def safety_margin(task: Task, s: Tensor) -> Tensor:
    """min_j (beta_j - |sigma_j(s)|) [B]: > 0 inside the scored safe set (search objective)."""
    beta = task.safety_beta.to(s.device, s.dtype)
    return (beta - task.safety_score(s).abs()).min(dim=1).values


def rollout(
    generator: nn.Module, controller: nn.Module, task: Task, s0: Tensor, z: Tensor
) -> tuple[Tensor, Tensor]:
    """Concrete trajectories from s0 [B, n] under latents z [K, B, latent]: the first unsafe
    step per sample [B] (-1 if none) and the safety margins of steps 0..K [K+1, B]."""
    s = s0
    unsafe = ~task.is_safe(s)
    first = torch.where(unsafe, 0, NOT_FALSIFIED).to(torch.long)
    margins = [safety_margin(task, s)]
    for t in range(z.shape[0]):
        s = task.step(s, controller(generator(z[t], task.condition(s))))
        bad = ~task.is_safe(s) | ~torch.isfinite(s).all(dim=1)
        first = torch.where(bad & (first < 0), t + 1, first)
        margins.append(safety_margin(task, s))
    return first, torch.stack(margins)


def search_objective(margins: Tensor) -> Tensor:
    """What the search minimises per sample: the worst margin over steps 1..K plus their mean.
    The mean term gives every z_t a gradient (the min alone only reaches the z's before the
    argmin step, and none at all when the argmin is the initial state)."""
    later = margins[1:]
    if later.shape[0] == 0:
        return margins[0]
    return later.min(dim=0).values + later.mean(dim=0)


def _earliest(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise earliest unsafe step, -1 meaning never."""
    big = torch.iinfo(torch.long).max
    a2, b2 = torch.where(a < 0, big, a), torch.where(b < 0, big, b)
    out = torch.minimum(a2, b2)
    return torch.where(out == big, NOT_FALSIFIED, out)


def _candidate_latents(
    task: Task, K: int, batch: int, samples: int, gen: torch.Generator, dtype, device
) -> Tensor:
    """[samples, K, batch, latent]: half uniform in the box, half random corners."""
    b = float(task.latent_bound)
    u = torch.rand(samples, K, batch, task.latent_dim, generator=gen, dtype=dtype)
    z = (2 * u - 1) * b
    n_corner = samples // 2
    if n_corner:
        z[:n_corner] = torch.sign(z[:n_corner]) * b
    return z.to(device)


def falsify(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    s0: Tensor,
    K: int,
    settings: FalsifySettings | None = None,
    *,
    seed: int = 0,
) -> FalsifyResult:
    """Search for unsafe trajectories from each state of s0 [B, n] within K steps, with the
    budget of `settings` (None: `FalsifySettings()`). The search runs in its `search_dtype`;
    witnesses are replayed in s0's dtype with the models as given."""
    if s0.ndim != 2 or s0.shape[1] != task.state_dim:
        raise ValueError(f"falsify needs states [B, {task.state_dim}], got {tuple(s0.shape)}")
    K, batch, device = int(K), s0.shape[0], s0.device
    opts = settings or FalsifySettings()
    check_dtype = s0.dtype
    search_dtype = opts.search_dtype or check_dtype
    g_search = _as_dtype(generator, search_dtype)
    c_search = _as_dtype(controller, search_dtype)
    s_search = s0.to(search_dtype)
    gen = torch.Generator().manual_seed(int(seed))
    bound = float(task.latent_bound)

    best_z = torch.zeros(K, batch, task.latent_dim, dtype=search_dtype, device=device)
    best_margin = torch.full((batch,), float("inf"), dtype=search_dtype, device=device)
    hits: list[tuple[Tensor, Tensor]] = []  # (state rows, their latents): unsafe in the search
    every = torch.arange(batch, device=device)
    n_samples = max(int(opts.samples), 1)
    candidates = _candidate_latents(task, K, batch, n_samples, gen, search_dtype, device)
    with torch.no_grad():
        # all sampled sequences in one batched rollout (sample-major: row j * batch + i)
        z_all = candidates.permute(1, 0, 2, 3).reshape(K, n_samples * batch, -1)
        first, margins = rollout(
            g_search, c_search, task, s_search.repeat(n_samples, 1), z_all
        )  # fmt: skip
        first = first.reshape(n_samples, batch)
        objective = search_objective(margins).reshape(n_samples, batch)
        for j, z in enumerate(candidates):
            _remember(hits, every, z, first[j])
            better = objective[j] < best_margin
            best_margin = torch.where(better, objective[j], best_margin)
            best_z[:, better] = z[:, better]

    # Gradient refinement of the worst sequences: the `pgd_fraction` of states closest to failing.
    n_pgd = min(batch, math.ceil(float(opts.pgd_fraction) * batch)) if opts.pgd_steps > 0 else 0
    rows = torch.argsort(best_margin)[:n_pgd]
    if n_pgd:
        z, s_rows = best_z[:, rows], s_search[rows]
        alpha = float(opts.step_size) * bound
        for _ in range(int(opts.pgd_steps)):
            z = z.detach().requires_grad_(True)
            with torch.enable_grad():
                first, margins = rollout(g_search, c_search, task, s_rows, z)
                (grad,) = torch.autograd.grad(search_objective(margins).sum(), z)
            _remember(hits, rows, z, first)
            with torch.no_grad():
                z = torch.clamp(z - alpha * torch.sign(grad), -bound, bound)
        with torch.no_grad():
            first, _ = rollout(g_search, c_search, task, s_rows, z)
        _remember(hits, rows, z, first)
    return _replay(generator, controller, task, s0, hits, check_dtype, K)


def _remember(hits: list[tuple[Tensor, Tensor]], rows: Tensor, z: Tensor, first: Tensor) -> None:
    found = first >= 0
    if bool(found.any()):
        hits.append((rows[found], z.detach()[:, found].clone()))


def _replay(generator, controller, task, s0, hits, dtype, K) -> FalsifyResult:
    """Keep, per state, the earliest unsafe witness that also holds in the checking dtype."""
    batch = s0.shape[0]
    first = torch.full((batch,), NOT_FALSIFIED, dtype=torch.long, device=s0.device)
    witness = torch.full((K, batch, task.latent_dim), float("nan"), dtype=dtype, device=s0.device)
    with torch.no_grad():
        for idx, z in hits:
            zi = z.to(dtype)
            f, _ = rollout(generator, controller, task, s0[idx], zi)
            cur = first[idx]
            improves = (f >= 0) & ((cur < 0) | (f < cur))
            witness[:, idx[improves]] = zi[:, improves]
            first[idx] = _earliest(cur, f)
    return FalsifyResult(first_unsafe=first, witnesses=witness)


def _as_dtype(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    params = list(module.parameters()) + list(module.buffers())
    floats = [p for p in params if p.is_floating_point()]
    if all(p.dtype == dtype for p in floats):
        return module
    import copy

    return copy.deepcopy(module).to(dtype)


def check_disjoint(verified_steps: Tensor, first_unsafe: Tensor, name: str = "controller") -> None:
    """Raise SoundnessError if any state is verified for a horizon that its witness violates."""
    verified_steps = torch.as_tensor(verified_steps).cpu()
    first_unsafe = torch.as_tensor(first_unsafe).cpu()
    if verified_steps.shape != first_unsafe.shape:
        raise ValueError(
            f"verified steps {tuple(verified_steps.shape)} and falsification results "
            f"{tuple(first_unsafe.shape)} differ in shape"
        )
    clash = (first_unsafe >= 0) & (first_unsafe <= verified_steps)
    if bool(clash.any()):
        idx = clash.nonzero(as_tuple=True)[0]
        examples = ", ".join(
            f"state {int(i)}: verified {int(verified_steps[i])} steps, unsafe at step "
            f"{int(first_unsafe[i])}"
            for i in idx[:5]
        )
        raise SoundnessError(
            f"SOUNDNESS BUG for {name}: {idx.numel()} state(s) are both verified safe and "
            f"falsified by a concrete trajectory ({examples}). A bound is not a bound."
        )
