"""Bound propagation as TensorDict modules: the last link of the design card's chain.

    ActionBounds:  (("state_box", "low"), ("state_box", "high"))
                   -> (("action_box", "low"), ("action_box", "high"))
                   a sound action box of controller(generator(z, condition(s))) over every z in
                   the latent box and every s in the state box (one bound pass)
    ReachBounds:   "state" -> (("reach", "low"), ("reach", "high")), "verified_steps"
                   the step-K box of K steps of differentiable reachability from point states
                   (what `SafetyLoss` scores), and the steps its own bounds verified safe

Both read the same generator and controller as `spvt_rl.models.chain`'s modules (plain models
or those chain modules) and keep the engine's fast paths: one persistent composition per
module, traced once. Keys are constructor arguments.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from spvt_rl.models.chain import unwrap
from spvt_rl.models.closed_loop import perception_module
from spvt_rl.tasks.base import Task
from spvt_rl.verify.dynamics_only import full_action_box
from spvt_rl.verify.reach import next_box, normalise_method, saturated_rows, step_inputs


class _BoundModule(TensorDictModuleBase):
    """Shared set-up: the models, the bound method and the persistent composition.
    `KEY_ROLES`: what each in_key and out_key holds (their counts are checked)."""

    KEY_ROLES: ClassVar[tuple[tuple[str, ...], tuple[str, ...]]] = ((), ())

    def __init__(
        self,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        *,
        method: str,
        image_eps: float,
        coupled: bool,
        bound_options: Mapping[str, Any] | None,
        in_keys: Sequence[NestedKey],
        out_keys: Sequence[NestedKey],
    ) -> None:
        super().__init__()
        roles_in, roles_out = self.KEY_ROLES
        if len(in_keys) != len(roles_in) or len(out_keys) != len(roles_out):
            raise ValueError(
                f"{type(self).__name__} takes {len(roles_in)} in_keys ({', '.join(roles_in)}) "
                f"and {len(roles_out)} out_keys ({', '.join(roles_out)}), got {list(in_keys)} "
                f"and {list(out_keys)}"
            )
        if image_eps < 0:
            raise ValueError(f"image_eps must be >= 0, got {image_eps}")
        self.generator = unwrap(generator)
        self.controller = unwrap(controller)
        self.task = task
        self.method = normalise_method(method)
        self.image_eps = float(image_eps)
        self.coupled = bool(coupled)
        self.bound_options = dict(bound_options or {})
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        # `perception_module` keeps references to the models (no copy), so parameter updates
        # reach it; a tuple keeps it out of this module's children (no duplicate parameters)
        self._composed = (perception_module(self.generator, self.controller, task.latent_bound),)

    def action_box(self, lo: Tensor, hi: Tensor):
        """Action box and coupling-row bounds over the latent box and the state box [lo, hi]."""
        return step_inputs(
            self.generator, self.controller, self.task, lo, hi, self.method, self.image_eps,
            coupled=self.coupled, module=self._composed[0], **self.bound_options,
        )  # fmt: skip


class ActionBounds(_BoundModule):
    """State box -> sound action box (see the module docstring)."""

    KEY_ROLES = (("state low", "state high"), ("action low", "action high"))

    def __init__(
        self,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        *,
        method: str = "crown",
        image_eps: float = 0.0,
        bound_options: Mapping[str, Any] | None = None,
        in_keys: Sequence[NestedKey] = (("state_box", "low"), ("state_box", "high")),
        out_keys: Sequence[NestedKey] = (("action_box", "low"), ("action_box", "high")),
    ) -> None:
        super().__init__(
            generator, controller, task, method=method, image_eps=image_eps, coupled=False,
            bound_options=bound_options, in_keys=in_keys, out_keys=out_keys,
        )  # fmt: skip

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lo, hi = (tensordict.get(key) for key in self.in_keys)
        if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[1] != self.task.state_dim:
            raise ValueError(
                f"ActionBounds expects {self.in_keys} of shape [B, {self.task.state_dim}], got "
                f"{tuple(lo.shape)} and {tuple(hi.shape)}"
            )
        if bool((lo > hi).any()):
            raise ValueError(f"state boxes with low > high in {self.in_keys}")
        a_lo, a_hi, _, _ = self.action_box(lo, hi)
        tensordict.set(self.out_keys[0], a_lo)
        tensordict.set(self.out_keys[1], a_hi)
        return tensordict


class ReachBounds(_BoundModule):
    """Point states -> step-K reachable box and verified steps (see the module docstring).

    Every sample is propagated for all K steps, also once its box left the safe set (a loss
    needs the step-K bounds of the hardest states most). With `skip_saturated`, a sample whose
    action box already covers the whole output range [-1, 1] takes that range at the later
    steps without another bound pass: still a sound box, and nearly always the one the pass
    would return (boxes only grow from there), at a fraction of the cost.
    """

    KEY_ROLES = (("state",), ("reach low", "reach high", "verified steps"))

    def __init__(
        self,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        *,
        horizon: int = 10,
        method: str = "crown",
        image_eps: float = 0.0,
        coupled: bool = True,
        skip_saturated: bool = True,
        bound_options: Mapping[str, Any] | None = None,
        in_keys: Sequence[NestedKey] = ("state",),
        out_keys: Sequence[NestedKey] = (("reach", "low"), ("reach", "high"), "verified_steps"),
    ) -> None:
        super().__init__(
            generator, controller, task, method=method, image_eps=image_eps, coupled=coupled,
            bound_options=bound_options, in_keys=in_keys, out_keys=out_keys,
        )  # fmt: skip
        self.skip_saturated = bool(skip_saturated)
        self.horizon = horizon

    @property
    def horizon(self) -> int:
        return self._horizon

    @horizon.setter
    def horizon(self, value: int) -> None:
        if int(value) != value or int(value) < 1:
            raise ValueError(f"the reach horizon K must be an integer >= 1, got {value}")
        self._horizon = int(value)

    def propagate(self, states: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(lo, hi, steps): the step-K box of every point state and the steps verified safe."""
        task = self.task
        lo = hi = states
        batch = states.shape[0]
        safe = task.box_is_safe(lo, hi)
        steps = torch.zeros(batch, dtype=torch.long, device=states.device)
        saturated = torch.zeros(batch, dtype=torch.bool, device=states.device)
        for _ in range(self.horizon):
            live = (~saturated).nonzero(as_tuple=True)[0]
            if live.numel() == batch:
                a_lo, a_hi, y_lo, y_hi = self.action_box(lo, hi)
                n_lo, n_hi = next_box(task, lo, hi, a_lo, a_hi, y_lo, y_hi)
            else:
                # saturated samples take the whole action range and the plain interval step
                a_lo, a_hi = full_action_box(task, batch, lo)
                n_lo, n_hi = task.step_bounds(lo, hi, a_lo, a_hi)
                if live.numel():
                    l_lo, l_hi, y_lo, y_hi = self.action_box(lo[live], hi[live])
                    a_lo, a_hi = a_lo.index_copy(0, live, l_lo), a_hi.index_copy(0, live, l_hi)
                    ln_lo, ln_hi = next_box(task, lo[live], hi[live], l_lo, l_hi, y_lo, y_hi)
                    n_lo, n_hi = n_lo.index_copy(0, live, ln_lo), n_hi.index_copy(0, live, ln_hi)
            if self.skip_saturated:
                saturated = saturated | saturated_rows(task, a_lo.detach(), a_hi.detach())
            lo, hi = n_lo, n_hi
            safe = safe & task.box_is_safe(lo, hi).detach()
            steps = steps + safe.long()
        return lo, hi, steps

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        states = tensordict.get(self.in_keys[0])
        if states.ndim != 2 or states.shape[1] != self.task.state_dim:
            raise ValueError(
                f"ReachBounds expects {self.in_keys[0]!r} of shape [B, {self.task.state_dim}], "
                f"got {tuple(states.shape)}"
            )
        lo, hi, steps = self.propagate(states)
        for key, value in zip(self.out_keys, (lo, hi, steps), strict=True):
            tensordict.set(key, value)
        return tensordict
