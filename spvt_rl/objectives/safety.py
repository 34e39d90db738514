"""The SPVT safety loss as a TorchRL `LossModule` (paper Eq. L_safety and the sampling score).

For initial states s_i (points), K steps of differentiable reachability through the frozen
generator, the controller and the task's sound interval dynamics give the step-K state box, and
the task's safety-score bounds on it [sigma_lo, sigma_hi] (each [B, m]). Then

    L_safety(s_i) = sum_j (|sigma_hi_ij| + |sigma_lo_ij|) / (K - 1)
    eta(s_i)      = L_safety(s_i) + sum_j max(0, |sigma_hi_ij| - beta_j) + max(0, |sigma_lo_ij| - beta_j)

`loss_safety` is `weight` x the batch mean of L_safety (weight = lambda_2 in the trainers; 1 by
default, i.e. exactly the paper's quantity). The module reads its states from the input
TensorDict (key `"state"`, remappable with `set_keys`) and, like TorchRL's prioritised losses,
also writes `eta` back into it. The output TensorDict holds `loss_safety` plus detached
diagnostics. It composes with any other TorchRL loss: the optimiser steps on the sum of all
`loss_*` entries.

Unlike verification, every sample is propagated for all K steps, also after its box became
unsafe (the loss needs the step-K bounds of the hardest states most). The bound method inside
the loss (`ibp`, `crown-ibp`, `crown`, `alpha-crown`) is independent of the verifier's.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from spvt_rl.models.chain import unwrap
from spvt_rl.tasks.base import Task
from spvt_rl.verify.modules import ReachBounds
from spvt_rl.verify.reach import check_controller_output


def frozen_copy(module: nn.Module) -> nn.Module:
    """A deep copy in eval mode whose parameters are plain buffers.

    The copy moves with `.to()` and is saved in `state_dict()`, but it has no parameters: no
    optimiser can pick it up and no gradient can reach it (gradients still flow *through* it).
    """
    frozen = copy.deepcopy(module).eval()
    for sub in frozen.modules():
        for name, param in list(sub._parameters.items()):
            if param is None:
                continue
            del sub._parameters[name]
            sub.register_buffer(name, param.detach().clone())
    return frozen


@dataclass
class SafetyTermSettings:
    """A trainer's safety term (`conf/config.yaml: loss`): its weight lambda_2, the bound
    method inside the loss, Assumption 1's epsilon, the saturated-sample skip and the coupled
    step (see `SafetyLoss`). The SPVT trainers' settings classes extend it."""

    lambda_safety: float = 1.0
    bounds: str = "crown"
    image_eps: float = 0.0
    skip_saturated: bool = True
    coupled_step: bool = True


def check_eval_batchnorm(module: nn.Module, what: str) -> None:
    """Sound, batch-independent bounds need BatchNorm's running statistics (eval mode)."""
    for sub in module.modules():
        if isinstance(sub, nn.modules.batchnorm._BatchNorm) and sub.training:
            raise ValueError(
                f"{what} has BatchNorm in training mode; bounds need eval mode (running "
                "statistics): call .eval() on it (its affine parameters still train)"
            )


def read_states(tensordict: TensorDictBase, key: NestedKey, task: Task, owner: str) -> Tensor:
    """The [B, state_dim] finite states a loss reads under `key`, with errors that name the
    key and the loss (`owner`)."""
    states = tensordict.get(key, None)
    if states is None:
        raise KeyError(
            f"{owner} reads initial states from {key!r}, which the input TensorDict lacks "
            f"(keys: {list(tensordict.keys(True, True))}); see set_keys()"
        )
    if states.ndim != 2 or states.shape[1] != task.state_dim:
        raise ValueError(
            f"{owner} expects {key!r} of shape [B, {task.state_dim}], got {tuple(states.shape)}"
        )
    if not torch.isfinite(states).all():
        raise ValueError(f"{key!r} contains NaN or infinite states")
    return states


class SafetyLoss(LossModule):
    """Differentiable K-step reachability loss; see the module docstring.

    Args:
        generator: the image generator g(z, condition), or its chain module
            (`spvt_rl.models.chain.generator_module`); a frozen copy is kept.
        controller: the controller being trained, or its chain module (`policy_module`; used
            as is: its parameters get gradients).
        task: the `Task` (dynamics, condition, latent box, safety scores, beta).
        horizon: K (>= 2); settable between calls (`loss.horizon = k`, curriculum).
        bounds: bound method inside the loss.
        image_eps: Assumption 1's L-inf epsilon (0: one composed bound pass).
        weight: factor on `loss_safety` (lambda_2).
        bound_options: extra keyword arguments for `compute_bounds` (the trainers pass
            `conf/config.yaml: loss.bound_options`).
        skip_saturated: no more bound passes for a sample once its action box is [-1, 1]
            (speed; see `reach_bounds`). The defaults of `bounds` and `skip_saturated` are
            those of `conf/config.yaml: loss`.
        coupled: step with the task's coupled step bounds where it has them (as
            `spvt_rl.verify.reach.reach` does); False: the action box alone.
    """

    @dataclass
    class _AcceptedKeys:
        """Input key `state` [B, state_dim]; `eta` is written back under its own key."""

        state: NestedKey = "state"
        eta: NestedKey = "eta"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        *,
        horizon: int = 10,
        bounds: str = "crown",
        image_eps: float = 0.0,
        weight: float = 1.0,
        bound_options: Mapping[str, Any] | None = None,
        skip_saturated: bool = True,
        coupled: bool = True,
    ) -> None:
        super().__init__()
        generator, controller = unwrap(generator), unwrap(controller)
        check_controller_output(controller, task)  # the loss assumes outputs in [-1, 1] too
        self.generator = frozen_copy(generator)
        self.controller = controller
        self.task = task
        # the chain's bound module: step-K boxes of differentiable reachability (its fast
        # paths: one persistent composition, traced once; the fused dense chain where allowed)
        self.reach = ReachBounds(
            self.generator, controller, task, horizon=horizon, method=bounds,
            image_eps=image_eps, coupled=coupled, skip_saturated=skip_saturated,
            bound_options=bound_options,
        )  # fmt: skip
        self.horizon = horizon  # K >= 2 (the score divides by K - 1)
        self.weight = float(weight)
        self.register_buffer("beta", torch.as_tensor(task.safety_beta, dtype=torch.float32))

    @classmethod
    def from_settings(
        cls,
        generator: nn.Module,
        controller: nn.Module,
        task: Task,
        settings: SafetyTermSettings,
        *,
        horizon: int,
        bound_options: Mapping[str, Any] | None = None,
    ) -> SafetyLoss:
        """The loss a trainer's `SafetyTermSettings` describe, at horizon K = `horizon`."""
        s = settings
        return cls(
            generator, controller, task, horizon=horizon, bounds=s.bounds, image_eps=s.image_eps,
            weight=s.lambda_safety, bound_options=bound_options, skip_saturated=s.skip_saturated,
            coupled=s.coupled_step,
        )  # fmt: skip

    @property
    def functional(self) -> bool:
        return False

    @property
    def horizon(self) -> int:
        return self.reach.horizon

    @horizon.setter
    def horizon(self, value: int) -> None:
        if int(value) != value or int(value) < 2:
            raise ValueError(f"the safety-loss horizon K must be an integer >= 2, got {value}")
        self.reach.horizon = int(value)

    @property
    def method(self) -> str:
        return self.reach.method

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.state]

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_safety", "safety", "eta", "sigma_lo", "sigma_hi", "verified_steps"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: key changes need no forwarding."""

    def reach_bounds(self, states: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Step-K box (lo, hi) of every point initial state, and the steps verified safe by
        this loss's own bounds along the way (diagnostic); see `ReachBounds`."""
        check_eval_batchnorm(self.controller, "the controller")
        return self.reach.propagate(states)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        states = read_states(tensordict, self.tensor_keys.state, self.task, "SafetyLoss")
        lo, hi, steps = self.reach_bounds(states)
        sig_lo, sig_hi = self.task.safety_score_bounds(lo, hi)
        if not (torch.isfinite(sig_lo).all() and torch.isfinite(sig_hi).all()):
            raise FloatingPointError("the step-K safety-score bounds are not finite")
        per_sample = (sig_hi.abs() + sig_lo.abs()).sum(-1) / (self.horizon - 1)
        beta = self.beta.to(sig_lo.device, sig_lo.dtype)
        excess = (torch.relu(sig_hi.abs() - beta) + torch.relu(sig_lo.abs() - beta)).sum(-1)
        eta = (per_sample + excess).detach()
        tensordict.set(self.tensor_keys.eta, eta)
        mean = per_sample.mean()
        return TensorDict(
            {
                "loss_safety": self.weight * mean,
                "safety": mean.detach(),
                "eta": eta,
                "sigma_lo": sig_lo.detach(),
                "sigma_hi": sig_hi.detach(),
                "verified_steps": steps,
            },
            batch_size=[],
        )
