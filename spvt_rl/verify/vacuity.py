"""Is a certificate about the controller at all? The dynamics-only line and the action widths.

A state is verified for K steps when every reachable box stays safe. If the controller's action
bound is the whole action range, that verdict is the same for every controller: it measures the
dynamics, not the network. Two diagnostics tell a user when that happens:

* the *dynamics-only* reach: the task's sound interval step with the action box set to the full
  controller-output range (`task.output_range`, [-1, 1]) at every step (no network; the
  coupled step needs a controller and does not apply; state splitting does). Its verified
  fraction is what ANY controller gets from the same interval dynamics (`reach` only takes
  controllers bounded to that range), so a certificate is *vacuous* when it does not rise
  above it (`vacuity`, rule below);
* at the initial point states, CROWN's action width (upper - lower of controller(generator(s, z))
  over the latent box, and the image eps when set) against the *sampled* width (max - min of the
  controller's output over `WIDTH_SAMPLES` latents: box corners and uniform draws). Widths are in
  controller-output units (the full range is 2), the max over action dimensions per state. The
  sampled width is a lower estimate of the true range (it leaves out the image eps); a CROWN
  width far above it is relaxation looseness, a sampled width near 2 means the images
  themselves carry little state information. In `run_spv` the CROWN width is that of the
  reach's own step-0 action box (the box the certificate starts from), so it costs no second
  bound pass.

Vacuity rule: with gain(K) = verified(K) - dynamics_only(K) for K = 0..K_max, a certificate is
vacuous when max_K gain(K) <= `VACUOUS_TOLERANCE` (0.01, an absolute fraction of the N states);
otherwise it is reported as max_K gain(K) and the first K that attains it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from spvt_rl.tasks.base import Task
from spvt_rl.verify.dynamics_only import (
    dynamics_only_reach,
)
from spvt_rl.verify.reach import action_bounds
from spvt_rl.verify.split import DEFAULT_MAX_PIECES

VACUOUS_TOLERANCE = 0.01
WIDTH_SAMPLES = 64
FULL_OUTPUT_WIDTH = 2.0
VACUOUS_TEXT = (
    "vacuous: this certificate is what any action gets; it does not depend on the controller"
)
_SAMPLED_IMAGES_PER_BATCH = 4096


# ---- the dynamics-only reach (spvt_rl.verify.dynamics_only) ------------------------------------
def dynamics_only_steps(
    task: Task, states: Tensor, K: int, reach_options: Mapping[str, Any] | None = None
) -> np.ndarray:
    """Verified-step counts [N] of point initial states under any action (`reach_options`:
    the run's split_widths / max_pieces; other reach options do not apply)."""
    opts = dict(reach_options or {})
    result = dynamics_only_reach(
        task, states, states, K,
        split_widths=opts.get("split_widths"),
        max_pieces=int(opts.get("max_pieces", DEFAULT_MAX_PIECES)),
    )  # fmt: skip
    return result.verified_steps.cpu().numpy()


# ---- action widths at the initial states -------------------------------------------------------
@dataclass
class ActionWidths:
    """Per state [N]: CROWN's action width and the sampled width, max over action dimensions."""

    crown: np.ndarray
    sampled: np.ndarray
    samples: int

    def summary(self) -> dict[str, float | int | str]:
        """Median and 90th percentile of both widths (JSON-ready)."""
        return {
            "crown_width_median": float(np.median(self.crown)),
            "crown_width_p90": float(np.percentile(self.crown, 90)),
            "sampled_width_median": float(np.median(self.sampled)),
            "sampled_width_p90": float(np.percentile(self.sampled, 90)),
            "latent_samples": int(self.samples),
            "aggregation": "max over action dimensions, controller-output units (full range 2)",
        }


def latent_samples(
    task: Task, n: int, seed: int, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """n latents [n, latent_dim]: half box corners (all of them when there are that few), the
    rest uniform in the box."""
    gen = torch.Generator().manual_seed(int(seed))
    dim, bound = task.latent_dim, float(task.latent_bound)
    n_corners = min(n // 2, 2**dim) if dim < 31 else n // 2
    if n_corners == 2**dim:
        bits = (torch.arange(n_corners)[:, None] >> torch.arange(dim)) & 1
        corners = bits.to(torch.float64) * 2 - 1
    else:
        corners = torch.randint(0, 2, (n_corners, dim), generator=gen).to(torch.float64) * 2 - 1
    uniform = torch.rand(n - n_corners, dim, generator=gen, dtype=torch.float64) * 2 - 1
    return (torch.cat([corners, uniform]) * bound).to(device=device, dtype=dtype)


def sampled_action_width(
    generator: nn.Module, controller: nn.Module, task: Task, states: Tensor, latents: Tensor
) -> Tensor:
    """max - min of controller(generator(z, condition(s))) over the given latents, [N, a]."""
    m = latents.shape[0]
    per_batch = max(1, _SAMPLED_IMAGES_PER_BATCH // m)
    out = []
    with torch.no_grad():
        for i in range(0, states.shape[0], per_batch):
            cond = task.condition(states[i : i + per_batch])
            b = cond.shape[0]
            z = latents.repeat(b, 1)
            c = cond.repeat_interleave(m, dim=0)
            a = controller(generator(z, c)).reshape(b, m, -1)
            out.append(a.amax(dim=1) - a.amin(dim=1))
    return torch.cat(out)


def action_widths(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    states: Tensor,
    method: str,
    *,
    image_eps: float = 0.0,
    chunk_size: int = 500,
    bound_options: Mapping[str, Any] | None = None,
    samples: int = WIDTH_SAMPLES,
    seed: int = 0,
    bounded: np.ndarray | None = None,
) -> ActionWidths:
    """CROWN and sampled action widths at the point states (models in dtype/device, eval):
    the bound method's action box over the latent box in chunks of `chunk_size` states, and
    max - min over `samples` latents (`sampled_action_width`). `bounded` [N]: widths already
    known (the reach's step-0 action boxes, `spvt_rl.verify.spv.reach_counts`), NaN where
    not; only the NaN states are bounded here."""
    n = states.shape[0]
    if bounded is None:
        crown = np.full(n, np.nan)
    else:
        crown = np.array(bounded, dtype=float)
        if crown.shape != (n,):
            raise ValueError(f"bounded widths must be [{n}], got {crown.shape}")
    todo = torch.from_numpy(np.flatnonzero(np.isnan(crown))).to(states.device)
    with torch.no_grad():
        for i in range(0, todo.numel(), max(int(chunk_size), 1)):
            rows = todo[i : i + chunk_size]
            s = states[rows]
            a_lo, a_hi = action_bounds(
                generator, controller, task, s, s, method, image_eps, **dict(bound_options or {})
            )
            crown[rows.cpu().numpy()] = (a_hi - a_lo).amax(dim=1).cpu().numpy()
    latents = latent_samples(task, samples, seed, states.dtype, states.device)
    sampled = sampled_action_width(generator, controller, task, states, latents)
    return ActionWidths(
        crown=crown, sampled=sampled.amax(dim=1).cpu().numpy(), samples=int(samples)
    )


# ---- the verdict -------------------------------------------------------------------------------
@dataclass
class Vacuity:
    """max_K (verified - dynamics_only), the first K attaining it, and whether that is within
    `tolerance` (the certificate is then vacuous)."""

    vacuous: bool
    max_gain: float
    max_gain_k: int
    tolerance: float = VACUOUS_TOLERANCE

    def describe(self) -> str:
        """One sentence for the reports."""
        if self.vacuous:
            return (
                f"{VACUOUS_TEXT} (verified - dynamics-only <= {self.tolerance:g} at every K; "
                f"largest {self.max_gain:+.3f} at K = {self.max_gain_k})"
            )
        return (
            f"informative: up to {self.max_gain:.3f} above the dynamics-only line "
            f"(max over K of verified - dynamics-only, at K = {self.max_gain_k})"
        )

    def as_dict(self) -> dict[str, float | int | bool]:
        return {
            "vacuous": self.vacuous,
            "max_gain_over_dynamics_only": self.max_gain,
            "max_gain_k": self.max_gain_k,
            "vacuity_tolerance": self.tolerance,
        }


def vacuity(
    verified_fraction: Sequence[float] | np.ndarray,
    dynamics_only_fraction: Sequence[float] | np.ndarray,
    tolerance: float = VACUOUS_TOLERANCE,
) -> Vacuity:
    """Apply the module's vacuity rule to two curves over K = 0..K_max."""
    verified = np.asarray(verified_fraction, dtype=float)
    dyn = np.asarray(dynamics_only_fraction, dtype=float)
    if verified.shape != dyn.shape or verified.ndim != 1 or verified.size == 0:
        raise ValueError(f"curves must be 1-D of one length, got {verified.shape}, {dyn.shape}")
    gain = verified - dyn
    k = int(np.argmax(gain))
    best = float(gain[k])
    return Vacuity(bool(best <= tolerance + 1e-12), best, k, float(tolerance))
