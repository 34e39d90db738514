"""RESPO's policy objective as a TorchRL `LossModule` (Ganai, Gao, Herbert 2023, "Iterative
reachability estimation for safe reinforcement learning").

A reachability estimation function p(s) in [0, 1] (the probability that the policy reaches a
violation from s; a `ValueOperator` with a logit output) switches the policy objective between
the reward (where p is small) and the cost (where it is large):

    A(s) = (1 - p(s)) (A_r(s) - lambda A_c(s)) - p(s) A_c(s)

with the reward and cost advantages A_r, A_c (GAE), a Lagrange multiplier lambda for the
feasible part, and PPO's clipped surrogate on A (TorchRL's `ClipPPOLoss`, which also fits the
reward critic). p is fitted by binary cross-entropy to the reachability Bellman target
c + (1 - c) gamma_p p(s'), c = 1 when the step ends in a violation (`reach_targets`); the cost
critic by smooth L1 to its GAE target. Output: `loss_objective`, `loss_critic`,
`loss_entropy` (from PPO; the first and last not while `train_actor` is False), `loss_cost_critic`,
`loss_reach`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss, LossModule


class RESPOLoss(LossModule):
    """PPO on RESPO's switched advantage, plus the cost critic and the reachability fit."""

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads (`set_keys` renames them)."""

        reward_advantage: NestedKey = "reward_advantage"
        cost_advantage: NestedKey = "cost_advantage"
        cost_value: NestedKey = "cost_value"
        cost_value_target: NestedKey = "cost_value_target"
        reach_logit: NestedKey = "reach_logit"
        reach_target: NestedKey = "reach_target"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        ppo: ClipPPOLoss,
        cost_critic: ValueOperator,
        reach: ValueOperator,
        *,
        lagrange: float = 0.0,
        cost_critic_coeff: float = 0.5,
    ) -> None:
        super().__init__()
        self.ppo = ppo
        self.cost_critic = cost_critic
        self.reach = reach
        self.cost_critic_coeff = float(cost_critic_coeff)
        self.register_buffer("lagrange", torch.tensor(float(lagrange)))
        self.train_actor = True  # False: critics and p only (a warm-up of fresh critics)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def switched_advantage(self, tensordict: TensorDictBase) -> torch.Tensor:
        """RESPO's A(s) (see the module docstring), from the fitted p(s) (no gradient)."""
        with torch.no_grad():
            p = torch.sigmoid(self.reach(tensordict.copy()).get(self.tensor_keys.reach_logit))
        a_r = tensordict.get(self.tensor_keys.reward_advantage)
        a_c = tensordict.get(self.tensor_keys.cost_advantage)
        return (1.0 - p) * (a_r - self.lagrange * a_c) - p * a_c

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict.copy()
        td.set(self.ppo.tensor_keys.advantage, self.switched_advantage(td))
        out = self.ppo(td)
        if not self.train_actor:
            out = out.exclude("loss_objective", "loss_entropy")
        cost_value = self.cost_critic(td.copy()).get(self.tensor_keys.cost_value)
        target = td.get(self.tensor_keys.cost_value_target)
        out.set(
            "loss_cost_critic",
            self.cost_critic_coeff * F.smooth_l1_loss(cost_value, target.detach()),
        )
        logit = self.reach(td.copy()).get(self.tensor_keys.reach_logit)
        out.set(
            "loss_reach",
            F.binary_cross_entropy_with_logits(logit, td.get(self.tensor_keys.reach_target)),
        )
        return out


def reach_targets(
    reach: ValueOperator, batch: TensorDictBase, cost_key: NestedKey, gamma: float
) -> torch.Tensor:
    """The reachability Bellman target c + (1 - c) gamma p(s') for every step of `batch`
    (c = the step's cost in {0, 1}, read at ("next", cost_key)); no gradient."""
    with torch.no_grad():
        nxt = batch.get("next").copy()
        p_next = torch.sigmoid(reach(nxt).get("reach_logit"))
        c = batch.get(("next", cost_key)).to(p_next.dtype)
        return c + (1.0 - c) * gamma * p_next
