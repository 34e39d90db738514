"""PPO anchor pretraining (the drone): TorchRL `Collector` + `ClipPPOLoss` + `GAE`.

The paper's table: lr 3e-4, 3000 warm-up steps, 2000 steps per update, minibatch 128, 80 epochs
per update, 200,000 steps, clip 0.2, GAE lambda 0.95, gamma 0.99, hidden (512, 512, 512, 100).
"Warm-up" is read as a linear learning-rate warm-up over the first 3000 environment steps (PPO
cannot use off-policy random warm-up frames: its importance ratio needs the behaviour policy's
log-probabilities). The trained controller's deterministic output is the policy's mode.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from spvt_rl import atomic
from spvt_rl.trainers.ppo_common import (
    PPOObjectiveSettings,
    make_collector,
    ppo_modules_for,
    ppo_update,
)

log = logging.getLogger(__name__)


@dataclass
class PPOSettings(PPOObjectiveSettings):
    """Hyperparameters of the PPO anchor (defaults: the paper's table)."""

    warmup_frames: int = 3000
    frames_per_batch: int = 2000
    epochs: int = 80
    total_frames: int = 200_000
    init_scale: float = 0.3

    def __post_init__(self) -> None:
        if self.frames_per_batch < 1 or self.total_frames < self.frames_per_batch:
            raise ValueError(
                "ppo needs frames_per_batch >= 1 and total_frames >= frames_per_batch "
                f"(got {self.frames_per_batch}, {self.total_frames})"
            )


def train_ppo_anchor(
    make_env: Callable[[], EnvBase],
    controller: nn.Module,
    action_dim: int,
    state_dim: int,
    settings: PPOSettings,
    rng: torch.Generator,
    *,
    logger: Any | None = None,
    checkpoint_path: str | Path | None = None,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> list[dict[str, float]]:
    """Train `controller` (in place) with PPO; checkpoints after every update and resumes.

    Returns one record per update (frames, mean reward per step, losses, exploration scale).
    """
    s = settings
    modules = ppo_modules_for(controller, action_dim, state_dim, s)
    modules.loss.to(device)
    optimizer = torch.optim.Adam(modules.loss.parameters(), lr=s.lr)
    frames, history = 0, []
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    if ckpt is not None and ckpt.is_file():
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        if state.get("settings") != _plain(asdict(s)):
            raise ValueError(
                f"PPO checkpoint {ckpt} has other settings; delete it or use the same settings"
            )
        modules.loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        frames, history = int(state["frames"]), list(state["history"])
        rng.set_state(state["rng"])
        log.info(f"anchor: resuming PPO at {frames} frames from {ckpt}")
    remaining = s.total_frames - frames
    if remaining < s.frames_per_batch:
        controller.eval()
        return history
    remaining -= remaining % s.frames_per_batch
    env = make_env()
    collector = make_collector(env, modules.actor, s.frames_per_batch, remaining, device=device)
    bar = tqdm(total=s.total_frames, initial=frames, desc="PPO frames", disable=not progress)
    try:
        for batch in collector:
            lr = s.lr * min(1.0, (frames + batch.numel()) / max(1, s.warmup_frames))
            for group in optimizer.param_groups:
                group["lr"] = lr
            controller.train()
            losses = ppo_update(
                batch,
                modules,
                optimizer,
                epochs=s.epochs,
                minibatch_size=s.minibatch_size,
                max_grad_norm=s.max_grad_norm,
                generator=rng,
            )
            collector.update_policy_weights_()
            frames += batch.numel()
            done = batch["next", "done"]
            record = {
                "frames": frames,
                "reward_per_step": float(batch["next", "reward"].mean()),
                "episodes_ended": float(done.sum()),
                "lr": lr,
                "scale": float(_scale(modules).mean()),
                **losses,
            }
            if not all(math.isfinite(v) for v in record.values()):
                raise FloatingPointError(f"PPO diverged after {frames} frames: {record}")
            history.append(record)
            if logger is not None:
                for k, v in record.items():
                    if k != "frames":
                        logger.log_scalar(f"ppo/{k}", v, step=frames)
            if ckpt is not None:
                payload = {
                    "loss": modules.loss.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "frames": frames,
                    "history": history,
                    "rng": rng.get_state(),
                    "settings": _plain(asdict(s)),
                }
                atomic.torch_save(payload, ckpt)
            bar.set_postfix(r=f"{record['reward_per_step']:.3f}", refresh=False)
            bar.update(batch.numel())
    finally:
        bar.close()
        collector.shutdown()
        if not env.is_closed:
            env.close()
    controller.eval()
    return history


def _scale(modules) -> torch.Tensor:
    for name, p in modules.actor.named_parameters():
        if "scale" in name:
            return p.detach().exp()
    return torch.zeros(1)


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
