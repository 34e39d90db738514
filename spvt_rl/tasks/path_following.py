"""What the three path-following tasks (taxi, lane, mini city) share.

State `s = (d, psi, *context)`: cross-track error d [m] (d > 0: left of the path), heading error
psi [rad] (psi > 0: turned left), then constant context dims the dynamics carry unchanged (the
lane task's town one-hot). The dynamics are the kinematic bicycle of `spvt_rl.dynamics.bicycle`
at a constant speed; the action is the steering angle phi = a * max_steer for the controller
output a in [-1, 1].

Safety is |d| < beta. The safety score is sigma = d (one score, threshold beta), the reward
1 - min(1, |d'| / beta). The generator condition is the whole state (context included).
The expert is a linear law phi = -(k_d d + k_psi psi), clipped to +-max_steer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from torch import Tensor

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.coupling import HeadingCoupledStep
from spvt_rl.tasks.render import Camera


def _check_range(name: str, r: Sequence[float]) -> tuple[float, float]:
    lo, hi = (float(x) for x in r)
    if not lo <= hi:
        raise ValueError(f"{name} must be [low, high] with low <= high, got {list(r)}")
    return lo, hi


@dataclass(frozen=True)
class PathParams:
    """A path-following task's vehicle and ranges: speed [m/s], wheelbase [m], time step [s],
    largest steering angle [rad], initial d and psi ranges [m], [rad], the safe half-width
    beta [m] and the expert's gains (k_d, k_psi)."""

    speed: float
    wheelbase: float
    dt: float
    max_steer: float
    d_range: Sequence[float]
    psi_range: Sequence[float]
    beta: float
    expert_gains: Sequence[float]


class PathFollowingTask(HeadingCoupledStep, Task):
    """A bicycle-model path-following task (subclasses add the camera and the context, and
    set `defaults`; any `PathParams` field can be overridden by keyword)."""

    context_names: tuple[str, ...] = ()
    image_shape = (1, 8, 16)
    action_dim = 1
    defaults: ClassVar[PathParams]

    def __init__(
        self,
        *,
        data_d_range: Sequence[float] | None = None,
        data_psi_range: Sequence[float] | None = None,
        episode_length: int = 200,
        latent_dim: int = 10,
        latent_bound: float = 1.0,
        render_factor: int = 4,
        **params: Any,
    ) -> None:
        known = [f.name for f in fields(PathParams)]
        unknown = sorted(set(params) - set(known))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} got unknown parameters {unknown}; its vehicle and "
                f"ranges are {known}"
            )
        p = replace(self.defaults, **params)
        speed, wheelbase, dt, max_steer = p.speed, p.wheelbase, p.dt, p.max_steer
        d_range, psi_range, beta, expert_gains = p.d_range, p.psi_range, p.beta, p.expert_gains
        if max_steer <= 0 or beta <= 0:
            raise ValueError(f"max_steer and beta must be positive (got {max_steer}, {beta})")
        self.dynamics = PathFollowingBicycle(speed=speed, wheelbase=wheelbase, dt=dt)
        self.max_steer = float(max_steer)
        self.d_range = _check_range("d_range", d_range)
        self.psi_range = _check_range("psi_range", psi_range)
        self.data_d_range = _check_range("data_d_range", data_d_range or d_range)
        self.data_psi_range = _check_range("data_psi_range", data_psi_range or psi_range)
        self.beta = float(beta)
        self.safety_beta = torch.tensor([self.beta])
        if len(expert_gains) != 2:
            raise ValueError(f"expert_gains must be (k_d, k_psi), got {list(expert_gains)}")
        self.expert_gains = (float(expert_gains[0]), float(expert_gains[1]))
        self.episode_length = int(episode_length)
        self.latent_dim = int(latent_dim)
        self.latent_bound = float(latent_bound)
        self.render_factor = int(render_factor)
        self.state_names = ("d", "psi", *self.context_names)
        self.condition_dim = self.state_dim

    # ---- distributions -----------------------------------------------------------------------
    def _uniform_states(
        self, n: int, generator: torch.Generator, d: tuple[float, float], psi: tuple[float, float]
    ) -> Tensor:
        u = torch.rand(n, 2, generator=generator)
        lo = torch.tensor([d[0], psi[0]])
        hi = torch.tensor([d[1], psi[1]])
        core = lo + (hi - lo) * u
        return torch.cat([core, self.sample_context(n, generator)], dim=1)

    def sample_context(self, n: int, generator: torch.Generator) -> Tensor:
        """Context dims [n, len(context_names)] (none by default)."""
        return torch.zeros(n, 0)

    def sample_initial_states(self, n: int, generator: torch.Generator) -> Tensor:
        return self._uniform_states(n, generator, self.d_range, self.psi_range)

    def sample_data_states(self, n: int, generator: torch.Generator) -> Tensor:
        return self._uniform_states(n, generator, self.data_d_range, self.data_psi_range)

    def initial_state_bounds(self) -> tuple[Tensor, Tensor]:
        """d_range x psi_range, context dims (one-hot) in [0, 1]."""
        n_context = len(self.context_names)
        lo = torch.tensor([self.d_range[0], self.psi_range[0], *([0.0] * n_context)])
        hi = torch.tensor([self.d_range[1], self.psi_range[1], *([1.0] * n_context)])
        return lo, hi

    # ---- generator condition -----------------------------------------------------------------
    def condition(self, s: Tensor) -> Tensor:
        return s

    def condition_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo, hi

    # ---- actions -----------------------------------------------------------------------------
    def output_to_action(self, a: Tensor) -> Tensor:
        return a * self.max_steer

    def action_to_output(self, u: Tensor) -> Tensor:
        return (u / self.max_steer).clamp(-1.0, 1.0)

    # ---- safety and reward -------------------------------------------------------------------
    def is_safe(self, s: Tensor) -> Tensor:
        return (s[:, 0].abs() < self.beta) & ~s.isnan().any(dim=1)

    def box_is_safe(self, lo: Tensor, hi: Tensor) -> Tensor:
        no_nan = ~(lo.isnan().any(dim=1) | hi.isnan().any(dim=1))
        return (lo[:, 0] > -self.beta) & (hi[:, 0] < self.beta) & no_nan

    def safety_score(self, s: Tensor) -> Tensor:
        return s[:, :1]

    def safety_score_bounds(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        return lo[:, :1], hi[:, :1]

    def reward(self, s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
        return 1.0 - (s_next[:, 0].abs() / self.beta).clamp(max=1.0)

    def expert_steering(self, s: Tensor) -> Tensor:
        """The expert's steering angle phi [rad], [B, 1] (clipped to +-max_steer)."""
        k_d, k_psi = self.expert_gains
        phi = -(k_d * s[:, 0:1] + k_psi * s[:, 1:2])
        return phi.clamp(-self.max_steer, self.max_steer)

    def expert_output(self, s: Tensor) -> Tensor:
        return self.action_to_output(self.expert_steering(s))

    # ---- the camera --------------------------------------------------------------------------
    def advance_progress(self, omega: TensorDict, s: Tensor, s_next: Tensor) -> TensorDict:
        """The camera moves along the path by v cos(psi) dt per step (omega's `progress`)."""
        step = self.dynamics.speed * self.dynamics.dt * torch.cos(s[:, 1].detach().cpu())
        out = omega.clone()
        out["progress"] = omega["progress"] + step.to(omega["progress"].dtype)
        return out

    def make_camera(self, **kwargs) -> Camera:
        options = {"factor": self.render_factor, "advance": self.advance_progress}
        options.update(kwargs)
        return Camera(self.build_scenes(), self.image_shape, scene_index=self.scene_of, **options)

    def build_scenes(self) -> list:
        raise NotImplementedError

    def scene_of(self, states: Tensor) -> Tensor:
        return torch.zeros(states.shape[0], dtype=torch.long)
