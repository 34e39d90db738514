"""RESPO's loss: the switched advantage and the reachability Bellman target, on real modules."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import ValueOperator

from spvt_rl.objectives.respo import RESPOLoss, reach_targets
from spvt_rl.trainers.ppo_common import make_ppo_modules
from tests.objectives.tiny_task import tiny_models


class Constant(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.tensor([value]))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.bias.expand(state.shape[0], 1) + 0 * state[:, :1]


def _loss(reach_logit: float, lagrange: float) -> RESPOLoss:
    _, ctrl = tiny_models()
    ppo = make_ppo_modules(ctrl, 1, 2, critic_hidden=(8,))
    cost = ValueOperator(Constant(0.0), in_keys=["state"], out_keys=["cost_value"])
    reach = ValueOperator(Constant(reach_logit), in_keys=["state"], out_keys=["reach_logit"])
    return RESPOLoss(ppo.loss, cost, reach, lagrange=lagrange)


def test_switched_advantage_follows_the_reachability_estimate():
    n = 6
    td = TensorDict(
        {"state": torch.randn(n, 2), "reward_advantage": torch.linspace(-1, 1, n)[:, None],
         "cost_advantage": torch.linspace(2, 0, n)[:, None]},
        [n],
    )  # fmt: skip
    a_r, a_c = td["reward_advantage"], td["cost_advantage"]
    lam = 0.5
    for logit in (-30.0, 0.0, 30.0):
        p = torch.sigmoid(torch.tensor(logit))
        got = _loss(logit, lam).switched_advantage(td)
        want = (1 - p) * (a_r - lam * a_c) - p * a_c
        torch.testing.assert_close(got, want)
    # p ~ 0: the reward objective with the Lagrangian; p ~ 1: only the cost
    torch.testing.assert_close(_loss(-30.0, lam).switched_advantage(td), a_r - lam * a_c)
    torch.testing.assert_close(_loss(30.0, lam).switched_advantage(td), -a_c)


def test_reach_target_is_one_at_a_violation_and_discounted_otherwise():
    reach = ValueOperator(Constant(0.0), in_keys=["state"], out_keys=["reach_logit"])  # p = 0.5
    batch = TensorDict(
        {"next": TensorDict({"state": torch.zeros(3, 2),
                             "cost": torch.tensor([[1.0], [0.0], [0.0]])}, [3])},
        [3],
    )  # fmt: skip
    target = reach_targets(reach, batch, "cost", gamma=0.9)
    torch.testing.assert_close(target, torch.tensor([[1.0], [0.45], [0.45]]))
