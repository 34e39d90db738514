"""The cached `anchor` stage: key, build (imitation or PPO), lookup and loading.

* Path following (tasks with an expert): imitation of `task.expert_output(s)` on (true image,
  expert output) pairs. The pairs are the images of a dataset stage with `data.n = pretrain.n`
  (the generator's own dataset when the sizes agree, so nothing is rendered twice).
* Drone (no expert): PPO in the task's TorchRL env, observations from the true camera by default
  (`pretrain.ppo.obs=generator`: from the cached generator with fresh z per step).

The stage holds `anchor.pt` (self-describing `MLPController` checkpoint, the deterministic
policy that verification and SPVT training use), `history.csv`, `info.json` and the
closed-loop summary `rollout.json` / `rollout.md` (+ `rollout_episodes.csv`): mean episode
reward over `pretrain.rollout_episodes` true-camera episodes of `pretrain.rollout_steps` steps,
and how many stayed safe (in lane / airborne) the whole episode. Tasks that ship an anchor
(`task.pretrained_anchor()`) return it instead.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor, nn

from spvt_rl.artifacts.dataset import dataset_key, ensure_dataset, imitation_data_config
from spvt_rl.artifacts.generator import ensure_generator, generator_stage
from spvt_rl.artifacts.run_copy import publish_stage
from spvt_rl.config import sibling_config, to_container
from spvt_rl.data import dataset as ds
from spvt_rl.loggers import close_logger, make_logger
from spvt_rl.models.checkpoint import build_module, load_module, save_checkpoint
from spvt_rl.models.init import init_to_constant_output
from spvt_rl.models.nuisance import LatentProjection, LatentWidthPenalty
from spvt_rl.reports.anchor import (
    EPISODES_FILE,
    ROLLOUT_FILE,
    ROLLOUT_MD,
    rollout_summary,
    write_rollout_files,
)
from spvt_rl.reports.tables import write_rows_csv
from spvt_rl.runtime import make_generator, resolve_device, seed_everything, torch_threads
from spvt_rl.stages import Stage, make_stage, task_key
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.tasks.env import make_task_env
from spvt_rl.tasks.rollout import closed_loop_rollout
from spvt_rl.trainers.imitation import ImitationSettings, ImitationTrainer
from spvt_rl.trainers.ppo_anchor import PPOSettings, train_ppo_anchor
from spvt_rl.trainers.settings import settings_from

log = logging.getLogger(__name__)

ANCHOR_FILE = "anchor.pt"
HISTORY_FILE = "history.csv"
TRAIN_STATE_FILE = "train_state.pt"

_IMITATION_KEYS = ("n", "epochs", "batch_size", "lr", "weight_decay", "val_fraction")


# ---- what kind of anchor -----------------------------------------------------------------------
def has_expert(task: Task) -> bool:
    """True when the task implements `expert_output` (checked on one data state)."""
    try:
        task.expert_output(task.sample_data_states(1, make_generator(0)))
    except NotImplementedError:
        return False
    return True


def anchor_method(cfg: DictConfig, task: Task) -> str:
    method = str(cfg.pretrain.method)
    if method == "auto":
        return "imitation" if has_expert(task) else "ppo"
    if method not in ("imitation", "ppo"):
        raise ValueError(f"pretrain.method must be auto, imitation or ppo, got {method!r}")
    if method == "imitation" and not has_expert(task):
        raise ValueError(f"task {task.name} has no expert to imitate; use pretrain.method=ppo")
    return method


def controller_arch(cfg: DictConfig, task: Task) -> dict[str, Any]:
    ctrl = to_container(cfg.controller)
    if ctrl.get("kind") != "mlp":
        raise ValueError(f"controller.kind={ctrl.get('kind')!r}: only mlp anchors are trained here")
    return {
        "kind": "mlp_controller",
        "image_shape": [int(x) for x in task.image_shape],
        "action_dim": int(task.action_dim),
        "hidden": [int(h) for h in ctrl["hidden"]],
        "batchnorm": bool(ctrl.get("batchnorm", False)),
    }


def _source_config(cfg: DictConfig) -> DictConfig | None:
    """Config of the anchor this one is fine-tuned from (`pretrain.finetune_from`), or None."""
    source = cfg.pretrain.get("finetune_from")
    return sibling_config(cfg, str(source)) if source else None


# ---- the stage ---------------------------------------------------------------------------------
def anchor_stage(cfg: DictConfig) -> Stage:
    task = make_task(cfg.task)
    method = anchor_method(cfg, task)
    pre = to_container(cfg.pretrain)
    parts: list[Any] = [method, task_key(cfg.task), controller_arch(cfg, task), int(cfg.seed)]
    if method == "imitation":
        parts += [
            {k: pre[k] for k in _IMITATION_KEYS},
            dataset_key(imitation_data_config(cfg)),
        ]
        source = _source_config(cfg)
        parts.append(anchor_stage(source).key if source is not None else None)
        if pre.get("project_latent"):
            parts.append({"project_latent": generator_stage(cfg).key})
        width_weight = _latent_width_weight(cfg)
        if width_weight > 0:
            parts.append(
                {"latent_width_weight": width_weight, "generator": generator_stage(cfg).key}
            )
    else:
        parts.append(pre["ppo"])
        if pre["ppo"]["obs"] == "generator":
            parts.append(generator_stage(cfg).key)
    return make_stage(cfg.home, task.name, "anchor", *parts)


def anchor_artifact(cfg: DictConfig, log_dir: Path | None = None) -> Path:
    """Folder of the anchor artifact, trained first when absent (and announced)."""
    stage = anchor_stage(cfg)
    resume = stage.path.with_name(stage.path.name + ".resume")

    def build(tmp: Path) -> None:
        with torch_threads(cfg.pretrain.get("threads")):
            _build_anchor(cfg, tmp, resume, log_dir or tmp)

    path = stage.build(build)
    if resume.exists():
        shutil.rmtree(resume, ignore_errors=True)
    return path


def ensure_anchor(cfg: DictConfig, log_dir: Path | None = None) -> nn.Module:
    """The task's anchor controller in eval mode (the task's own when it ships one).

    The returned module carries `artifact_dir` (the stage folder, or None for shipped anchors).
    """
    task = make_task(cfg.task)
    pretrained = task.pretrained_anchor()
    if pretrained is not None:
        return pretrained
    path = anchor_artifact(cfg, log_dir)
    anchor = load_module(path / ANCHOR_FILE).to(resolve_device(cfg.device))
    anchor.artifact_dir = path
    return anchor


def _build_anchor(cfg: DictConfig, out: Path, resume: Path, log_dir: Path) -> None:
    t0 = time.perf_counter()
    task = make_task(cfg.task)
    device = resolve_device(cfg.device)
    rng = seed_everything(int(cfg.seed))
    method = anchor_method(cfg, task)
    arch = controller_arch(cfg, task)
    controller = build_module(arch).to(device)
    logger = make_logger(cfg.logger, log_dir, "anchor", hparams=cfg)
    resume.mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {"method": method, "task": task.name}
    if method == "imitation":
        history, extra = _train_imitation(cfg, task, controller, rng, logger, resume, device)
        info.update(extra)
    else:
        history = _train_ppo(cfg, task, controller, rng, logger, resume, device)
        info["frames"] = history[-1]["frames"] if history else 0
    info["train_seconds"] = round(time.perf_counter() - t0, 2)
    close_logger(logger)
    controller.eval()
    save_checkpoint(out / ANCHOR_FILE, controller, arch, info=info)
    write_rows_csv(out / HISTORY_FILE, history)
    summary = write_rollout_summary(cfg, task, controller, out)
    info["rollout"] = summary
    (out / "info.json").write_text(json.dumps(info, indent=2) + "\n")


def _train_imitation(cfg, task, controller, rng, logger, resume, device):
    data_cfg = imitation_data_config(cfg)
    images, states = ds.dataset_tensors(ensure_dataset(data_cfg))
    targets = task.expert_output(states.float())
    if targets.ndim == 1:
        targets = targets.unsqueeze(1)
    settings = settings_from(ImitationSettings, to_container(cfg.pretrain))
    source = _source_config(cfg)
    if source is not None:
        src_dir = anchor_artifact(source)
        state = load_module(src_dir / ANCHOR_FILE).state_dict()
        try:
            controller.load_state_dict(state)
        except RuntimeError as err:
            raise ValueError(
                f"cannot fine-tune {task.name}'s anchor from {cfg.pretrain.finetune_from}'s "
                f"({src_dir}): the controller architectures differ: {err}"
            ) from err
        log.info(f"anchor: fine-tuning from {cfg.pretrain.finetune_from} ({src_dir})")
    n = images.shape[0]
    perm = torch.randperm(n, generator=make_generator(int(cfg.seed) + 3))
    n_val = round(settings.val_fraction * n)
    val, tr = perm[:n_val], perm[n_val:]
    projection = _latent_projection(cfg, controller)
    after_step = projection.project_ if projection is not None else None
    penalty = _latent_width_penalty(cfg, task)
    trainer = ImitationTrainer(
        controller, settings, rng, logger=logger, after_step=after_step, penalty=penalty
    )
    images = images.float().to(device)
    targets = targets.float().to(device)
    history = trainer.fit(
        images[tr],
        targets[tr],
        val_images=images[val],
        val_targets=targets[val],
        checkpoint_path=resume / TRAIN_STATE_FILE,
        progress=bool(cfg.pretrain.progress),
    )
    extra = {
        "finetuned_from": cfg.pretrain.get("finetune_from"),
        "latent_leakage": projection.leakage(controller) if projection is not None else None,
        "latent_width": float(penalty.width(controller).detach()) if penalty is not None else None,
        "n_pairs": n,
        "n_val": int(n_val),
        "dataset_key": dataset_key(data_cfg),
        "expert_output_std": float(targets.std()),
        "val_mse": history[-1].get("val_mse") if history else None,
        "train_mse": history[-1].get("train_mse") if history else None,
    }
    return history, extra


def _latent_projection(cfg: DictConfig, controller: nn.Module) -> LatentProjection | None:
    """`pretrain.project_latent`: the cached generator's projection, applied to `controller`."""
    if not cfg.pretrain.get("project_latent"):
        return None
    projection = LatentProjection(ensure_generator(cfg))
    projection.project_(controller)
    log.info("anchor: first layer kept orthogonal to the generator's latent directions")
    return projection


def _latent_width_weight(cfg: DictConfig) -> float:
    """`pretrain.latent_width_weight`, or 0 under `pretrain.project_latent` (the projection makes
    the latent width exactly zero, so the term would add nothing)."""
    if cfg.pretrain.get("project_latent"):
        return 0.0
    weight = float(cfg.pretrain.get("latent_width_weight") or 0.0)
    if weight < 0:
        raise ValueError(f"pretrain.latent_width_weight must be >= 0, got {weight}")
    return weight


def _latent_width_penalty(cfg: DictConfig, task: Task) -> LatentWidthPenalty | None:
    """`pretrain.latent_width_weight` > 0: the soft latent invariance of the cached generator."""
    weight = _latent_width_weight(cfg)
    if weight == 0:
        return None
    penalty = LatentWidthPenalty(ensure_generator(cfg), task.latent_bound, weight)
    log.info(f"anchor: imitation + {weight:g} x the first layer's latent width")
    return penalty


def _train_ppo(cfg, task, controller, rng, logger, resume, device):
    ppo = to_container(cfg.pretrain.ppo)
    settings = settings_from(PPOSettings, ppo)
    obs = str(ppo.get("obs", "camera"))
    generator = None
    if obs == "generator":
        generator = ensure_generator(cfg)
    elif obs != "camera":
        raise ValueError(f"pretrain.ppo.obs must be camera or generator, got {obs!r}")
    init = str(ppo.get("init", "auto"))
    if init == "auto":
        init = "hover" if getattr(task, "hover_output", None) is not None else "default"
    if init == "hover":
        init_to_constant_output(controller, hover_output_of(task, rng))
    elif init != "default":
        raise ValueError(f"pretrain.ppo.init must be auto, default or hover, got {init!r}")

    def make_env():
        return make_task_env(
            task,
            int(ppo["num_envs"]),
            obs=obs,
            generator=generator,
            seed=int(cfg.seed),
            device=device,
        )

    return train_ppo_anchor(
        make_env,
        controller,
        task.action_dim,
        task.state_dim,
        settings,
        rng,
        logger=logger,
        checkpoint_path=resume / TRAIN_STATE_FILE,
        progress=bool(cfg.pretrain.progress),
        device=device,
    )


def hover_output_of(task: Task, rng: torch.Generator) -> Tensor:
    """Mean controller output of the task's `hover_output` law over initial states."""
    law = getattr(task, "hover_output", None)
    if law is None:
        raise ValueError(f"pretrain.ppo.init=hover needs a task with hover_output ({task.name})")
    return law(task.sample_initial_states(256, rng)).mean(dim=0)


# ---- closed-loop summary -----------------------------------------------------------------------
def write_rollout_summary(cfg: DictConfig, task: Task, controller: nn.Module, out: Path) -> dict:
    """Closed-loop true-camera episodes -> rollout.json, rollout.md, rollout_episodes.csv."""
    episodes, steps = int(cfg.pretrain.rollout_episodes), int(cfg.pretrain.rollout_steps)
    t0 = time.perf_counter()
    rows = closed_loop_rollout(
        task,
        controller,
        episodes=episodes,
        steps=steps,
        seed=int(cfg.seed) + 1000,
        device=resolve_device(cfg.device),
    )
    summary = rollout_summary(rows, steps)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    write_rollout_files(out, task.name, rows, summary, episodes, steps)
    return summary


# ---- into a run directory ----------------------------------------------------------------------
def publish_anchor(cfg: DictConfig, out_dir: Path) -> Path | None:
    """Build or reuse the anchor stage; copy its summary files into the run directory `out_dir`
    (the body of `python -m spvt_rl.pretrain`). None for tasks that ship their anchor."""
    files = (ROLLOUT_FILE, ROLLOUT_MD, EPISODES_FILE, HISTORY_FILE, "info.json")
    published = publish_stage(cfg, out_dir, "anchor", anchor_artifact, files)
    if published is None:
        return None
    task, path, seconds = published
    summary = json.loads((path / ROLLOUT_FILE).read_text())
    log.info(
        f"anchor {task.name}: mean episode reward {summary['mean_reward']:.2f} over "
        f"{summary['episodes']} true-camera episodes, stayed safe in {summary['stayed_safe']}/"
        f"{summary['episodes']} ({seconds:.1f} s) -> {path}"
    )
    return path
