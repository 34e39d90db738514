"""A robust discrete-time control barrier function for the bicycle path-following tasks, as a
closed-form safety layer (the SAC-RCBF baseline, Emam et al. 2022).

The barrier looks ahead along the heading, so the steering acts on it within one step:

    h(s) = beta (1 - margin) - |d + T v sin(psi)|          (T = lookahead seconds)

and the layer keeps the discrete-time CBF condition h(s') >= (1 - gamma) h(s) on the known
dynamics (`spvt_rl.dynamics.bicycle`). With d' = d + v dt sin(psi) (the action does not move
it) and psi' = psi + (v dt / L) tan(phi), the condition is |d' + T v sin(psi')| <= r with
r = beta (1 - margin) - (1 - gamma) h(s), i.e. an interval of steering angles: the constraint is
one-dimensional, so the QP of the original method has a closed form, the projection of the
policy's action onto that interval (`torch.clamp`, differentiable in the action). Where the
interval is empty (no steering satisfies the condition) the layer steers to the action that
makes |d' + T v sin(psi')| smallest. `margin` is the robust part: a share of beta kept free
for model error (the dynamics here are known exactly, so it is a design margin).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spvt_rl.dynamics.bicycle import PathFollowingBicycle
from spvt_rl.tasks.base import Task


class PathFollowingCBF(nn.Module):
    """`forward(state, action) -> safe action`: the projection described in the module doc.

    `action` is the controller output in [-1, 1] (the task's convention), `state` the true SI
    state (privileged: the layer exists during training only, see `trainer=sac_rcbf`).
    """

    def __init__(
        self, task: Task, *, gamma: float = 0.1, lookahead_s: float = 0.5, margin: float = 0.05
    ) -> None:
        super().__init__()
        dynamics = getattr(task, "dynamics", None)
        if not isinstance(dynamics, PathFollowingBicycle) or task.action_dim != 1:
            raise ValueError(
                f"the closed-form CBF layer needs a bicycle path-following task with one steering "
                f"action (taxi, lane, minicity, carla_ref); task {task.name!r} has "
                f"{type(dynamics).__name__} dynamics and {task.action_dim} actions"
            )
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"CBF gamma must be in (0, 1], got {gamma}")
        if lookahead_s <= 0:
            raise ValueError(f"CBF lookahead_s must be positive, got {lookahead_s}")
        if not 0.0 <= margin < 1.0:
            raise ValueError(f"CBF margin must be in [0, 1), got {margin}")
        self.task = task
        self.gamma = float(gamma)
        self.margin = float(margin)
        self.speed = dynamics.speed
        self.dt = dynamics.dt
        self.turn_gain = dynamics.turn_gain
        self.reach = lookahead_s * dynamics.speed  # T v
        self.beta = float(task.safety_beta[0]) * (1.0 - self.margin)
        self.full_steer = float(task.output_to_action(torch.ones(1, 1)).reshape(-1)[0])

    def barrier(self, state: Tensor) -> Tensor:
        """h(s) [B] (positive: inside the look-ahead safe set)."""
        d, psi = state[:, 0], state[:, 1]
        return self.beta - (d + self.reach * torch.sin(psi)).abs()

    def interval(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """The controller-output interval [lo, hi] (each [B, 1]) that keeps the CBF condition;
        a single point (the best effort action) where no action does."""
        d, psi = state[:, 0], state[:, 1]
        d_next = d + self.speed * self.dt * torch.sin(psi)
        r = self.beta - (1.0 - self.gamma) * self.barrier(state)
        sin_lo = (-r - d_next) / self.reach
        sin_hi = (r - d_next) / self.reach
        feasible_sin = (r >= 0) & (sin_lo <= 1.0) & (sin_hi >= -1.0)
        psi_lo = torch.asin(sin_lo.clamp(-1.0, 1.0))
        psi_hi = torch.asin(sin_hi.clamp(-1.0, 1.0))
        a_lo = self._output_for_heading(psi_lo, psi)
        a_hi = self._output_for_heading(psi_hi, psi)
        # the best-effort action: head for d' + T v sin(psi') = 0
        psi_best = torch.asin((-d_next / self.reach).clamp(-1.0, 1.0))
        a_best = self._output_for_heading(psi_best, psi).clamp(-1.0, 1.0)
        feasible = feasible_sin & (a_lo <= 1.0) & (a_hi >= -1.0)
        lo = torch.where(feasible, a_lo.clamp(-1.0, 1.0), a_best)
        hi = torch.where(feasible, a_hi.clamp(-1.0, 1.0), a_best)
        return lo.unsqueeze(1), hi.unsqueeze(1)

    def _output_for_heading(self, psi_next: Tensor, psi: Tensor) -> Tensor:
        """The controller output whose steering turns psi into psi_next (outside [-1, 1] when no
        steering within the limit does; the arctan keeps |phi| < pi / 2)."""
        return torch.atan((psi_next - psi) / self.turn_gain) / self.full_steer

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        if state.ndim != 2 or state.shape[1] != self.task.state_dim:
            raise ValueError(
                f"CBF layer expects state [B, {self.task.state_dim}], got {tuple(state.shape)}"
            )
        if action.shape != (state.shape[0], 1):
            raise ValueError(
                f"CBF layer expects action [{state.shape[0]}, 1], got {tuple(action.shape)}"
            )
        lo, hi = self.interval(state.to(action.dtype))
        return torch.clamp(action, lo, hi)

    def extra_repr(self) -> str:
        return (
            f"gamma={self.gamma}, lookahead={self.reach / self.speed if self.speed else 0:g} s, "
            f"margin={self.margin}, beta_eff={self.beta:g}"
        )
