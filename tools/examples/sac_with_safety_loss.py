"""SafetyLoss inside a TorchRL SAC agent: the safety term is one more `loss_*` entry.

    python tools/examples/sac_with_safety_loss.py                 # lane, small random networks
    python tools/examples/sac_with_safety_loss.py --reference-dir ../shared/reference/spvt_carla

The agent is plain TorchRL: the task's env with the `GeneratorObservation` transform
(observations from the generator g with fresh z each step), a `Collector`, a `TensorDictReplayBuffer`, `SACLoss` with two Q-networks on the
privileged state, and `SoftUpdate`. The actor's mean *is* the controller that verification
sees (a TruncatedNormal around controller(image) on [-1, 1]). Each gradient step adds
`SafetyLoss` on a few initial states to the SAC losses and steps one optimiser on their sum.
At the end it prints the safety loss and the verified fraction (the loss's own bounds) on
fixed initial states before and after.
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from spvt_rl.models.chain import generator_module, policy_module
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.objectives import SafetyLoss
from spvt_rl.tasks import make_task
from spvt_rl.tasks.env import make_task_env
from spvt_rl.trainers.ppo_common import make_actor


def models(args):
    """(task, generator, controller): the authors' CARLA models, or small random ones on lane."""
    if args.reference_dir:
        task = make_task({"name": "carla_ref", "params": {"reference_dir": args.reference_dir}})
        return task, task.pretrained_generator(), task.pretrained_anchor()
    task = make_task({"name": "lane"})
    torch.manual_seed(args.seed)
    gen = MLPGenerator(task.latent_dim, task.condition_dim, task.image_shape, hidden=(64, 64))
    ctrl = MLPController(task.image_shape, task.action_dim, hidden=(32, 16))
    return task, gen.eval(), ctrl.eval()


def safety_report(loss: SafetyLoss, states: torch.Tensor) -> str:
    with torch.no_grad():
        out = loss(TensorDict({"state": states}, [states.shape[0]]))
    verified = float((out["verified_steps"] >= loss.horizon).float().mean())
    return f"safety loss {float(out['safety']):.4f}, verified (K={loss.horizon}) {verified:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-dir", default=None, help="authors' CARLA models (optional)")
    parser.add_argument("--frames", type=int, default=300, help="environment steps in total")
    parser.add_argument("--horizon", type=int, default=5, help="safety-loss horizon K")
    parser.add_argument("--bounds", default="crown", help="bound method inside the loss")
    parser.add_argument("--lambda-safety", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    task, generator, controller = models(args)
    env = make_task_env(task, 4, obs="generator", generator=generator, seed=args.seed)
    actor = make_actor(controller, task.action_dim, init_scale=0.2)
    qnet = ValueOperator(
        MLP(in_features=task.state_dim + task.action_dim, out_features=1, num_cells=[64, 64]),
        in_keys=["state", "action"],
    )
    sac = SACLoss(actor, qnet, num_qvalue_nets=2, action_spec=env.action_spec)
    sac.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    target = SoftUpdate(sac, tau=0.01)
    # the design card's chain: g as a ("state", "latent") -> "image" module, the controller as
    # "image" -> "action" (the module the actor's mean wraps); the loss bounds through both
    safety = SafetyLoss(
        generator_module(generator, task.condition), policy_module(controller), task,
        horizon=args.horizon, bounds=args.bounds, weight=args.lambda_safety,
    )  # fmt: skip
    optimizer = torch.optim.Adam(sac.parameters(), lr=3e-4)  # includes the controller
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=64)
    collector = Collector(
        env, actor, frames_per_batch=100, total_frames=args.frames,
        exploration_type=ExplorationType.RANDOM,
    )  # fmt: skip

    g = torch.Generator().manual_seed(args.seed + 1)
    probe = task.sample_initial_states(64, g)
    print(f"before: {safety_report(safety, probe)}")
    for i, batch in enumerate(collector):
        buffer.extend(batch.reshape(-1))
        for _ in range(4):
            sample = buffer.sample()
            initial = TensorDict({"state": task.sample_initial_states(16, g)}, [16])
            losses = sac(sample).update(safety(initial))
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            target.step()
        collector.update_policy_weights_()
        reward = float(batch["next", "reward"].mean())
        print(
            f"batch {i + 1}: reward/step {reward:.3f}, loss_actor "
            f"{float(losses['loss_actor'].detach()):.3f}, loss_safety "
            f"{float(losses['loss_safety'].detach()):.4f}"
        )
    collector.shutdown()
    print(f"after:  {safety_report(safety, probe)}")


if __name__ == "__main__":
    main()
