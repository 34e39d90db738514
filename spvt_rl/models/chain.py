"""The design card's chain as TensorDict modules: generator -> policy on documented keys.

    generator_module:  ("state", "latent") -> "image"     image = g(z, condition(state))
    policy_module:     "image" -> "action"                the controller (what PPO's actor wraps)

`TensorDictSequential(generator_module(...), policy_module(...))` is the closed loop's
perception-control step on generated images; the bound modules of `spvt_rl.verify.modules`
read the same models and write sound boxes. Keys are arguments, so a user's agent wires its own
names instead of learning ours.
"""

from __future__ import annotations

from collections.abc import Callable

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn


class ConditionedGenerator(nn.Module):
    """image = generator(latent, condition(state)): the generator on states instead of its
    condition vector (`condition` is the task's, e.g. `task.condition`)."""

    def __init__(self, generator: nn.Module, condition: Callable[[Tensor], Tensor]) -> None:
        super().__init__()
        self.generator = generator
        self.condition = condition

    def forward(self, state: Tensor, latent: Tensor) -> Tensor:
        if state.shape[:-1] != latent.shape[:-1]:
            raise ValueError(
                f"state {tuple(state.shape)} and latent {tuple(latent.shape)} need the same "
                "batch shape"
            )
        return self.generator(latent, self.condition(state))


def generator_module(
    generator: nn.Module,
    condition: Callable[[Tensor], Tensor],
    *,
    in_keys: tuple[NestedKey, NestedKey] = ("state", "latent"),
    out_key: NestedKey = "image",
) -> TensorDictModule:
    """The generator as a TensorDict module: (state, latent) -> image."""
    return TensorDictModule(
        ConditionedGenerator(generator, condition), in_keys=list(in_keys), out_keys=[out_key]
    )


def policy_module(
    controller: nn.Module, *, in_key: NestedKey = "image", out_key: NestedKey = "action"
) -> TensorDictModule:
    """The controller as a TensorDict module: image -> action (deterministic, in [-1, 1])."""
    return TensorDictModule(controller, in_keys=[in_key], out_keys=[out_key])


def unwrap(module: nn.Module) -> nn.Module:
    """The plain model inside a chain module (a `TensorDictModule` from this file, or the model
    itself), so bound code that needs the raw layers takes either."""
    if isinstance(module, TensorDictModule):
        inner = module.module
        return inner.generator if isinstance(inner, ConditionedGenerator) else inner
    return module
