"""The cached `generator` stage: key, build (cGAN training), lookup and loading.

The stage is keyed by the dataset stage's key and the generator, GAN and task configs. Its
artifact folder holds:

* `generator.pt`: self-describing checkpoint (`load_module` rebuilds MLP or CNN generators);
* `encoder.pt`, `discriminator.pt`: the cGAN's training-only networks (the encoder warm-starts
  the Assumption-1 inversion; both seed fine-tuning, e.g. minicity from lane);
* `heldout_index.pt`: dataset indices never used for training (metrics, PNG, inversion);
* `metrics.json`, `history.csv`, `generated_vs_real.png`: held-out reconstruction metrics,
  per-epoch losses, and real held-out images beside generated ones for the same states;
* `assumption1.json` (written later by `spvt_rl.artifacts.assumption1`).

Tasks that ship a generator (`task.pretrained_generator()`, e.g. carla_ref) return it instead.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor, nn

from spvt_rl.artifacts.dataset import dataset_key, ensure_dataset
from spvt_rl.artifacts.run_copy import publish_stage
from spvt_rl.config import sibling_config, to_container
from spvt_rl.data import dataset as ds
from spvt_rl.loggers import close_logger, log_scalars, make_logger
from spvt_rl.models.checkpoint import build_module, load_checkpoint, load_module, save_checkpoint
from spvt_rl.models.discriminator import init_orthogonal_
from spvt_rl.models.init import init_generator_
from spvt_rl.reports.generator import save_preview
from spvt_rl.reports.tables import write_history_csv
from spvt_rl.runtime import make_generator, resolve_device, seed_everything, torch_threads
from spvt_rl.stages import Stage, make_stage, task_key
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.diffusion import DiffusionSettings, fit_diffusion, heldout_sample_metrics
from spvt_rl.trainers.gan import CGANTrainer, GANSettings, heldout_metrics
from spvt_rl.trainers.settings import settings_from

log = logging.getLogger(__name__)

GENERATOR_FILE = "generator.pt"
ENCODER_FILE = "encoder.pt"
DISCRIMINATOR_FILE = "discriminator.pt"
HELDOUT_FILE = "heldout_index.pt"
METRICS_FILE = "metrics.json"
HISTORY_FILE = "history.csv"
PREVIEW_FILE = "generated_vs_real.png"
TRAIN_STATE_FILE = "train_state.pt"
ASSUMPTION1_FILE = "assumption1.json"

# gan.* keys that change what is trained (the others only change how it is shown)
_GAN_KEY_FIELDS = (
    "epochs",
    "min_steps",
    "batch_size",
    "lr",
    "lr_min",
    "beta1",
    "beta2",
    "l1_weight",
    "adv_weight",
    "ortho_weight",
    "latent_reg_weight",
    "prior_weight",
    "prior_projections",
    "loss",
    "reconstruction",
    "disc_channels",
    "disc_hidden",
    "heldout_fraction",
    "max_train",
)


# ---- data --------------------------------------------------------------------------------------
def load_generator_data(cfg: DictConfig, task: Task) -> dict[str, Any]:
    """The dataset stage's images and states with a seeded train/held-out split.

    Returns {"key", "images", "states", "train_index", "heldout_index"} (CPU tensors).
    """
    data = ensure_dataset(cfg)
    images, states = ds.dataset_tensors(data)
    key = dataset_key(cfg)
    n = images.shape[0]
    if images.shape[1:] != tuple(task.image_shape):
        raise ValueError(
            f"dataset images have shape {tuple(images.shape[1:])}, task {task.name} expects "
            f"{tuple(task.image_shape)}"
        )
    if states.shape != (n, task.state_dim):
        raise ValueError(
            f"dataset states have shape {tuple(states.shape)}, expected ({n}, {task.state_dim})"
        )
    train_index, heldout_index = ds.train_heldout_split(
        n, float(cfg.gan.heldout_fraction), seed=int(cfg.seed)
    )
    if cfg.gan.max_train is not None:
        train_index = train_index[: int(cfg.gan.max_train)]
    return {
        "key": key,
        "images": images,
        "states": states,
        "train_index": train_index,
        "heldout_index": heldout_index,
    }


def condition_scale_for(conditions: Tensor) -> list[float]:
    """Per-feature constants that map the training conditions into [-1, 1] (1 for constants)."""
    peak = conditions.abs().amax(dim=0)
    return [float(1.0 / p) if p > 1e-12 else 1.0 for p in peak.tolist()]


# ---- architecture ------------------------------------------------------------------------------
def resolve_latent_dim(cfg: DictConfig, task: Task, latent_dim: int | None = None) -> int:
    if latent_dim is not None:
        return int(latent_dim)
    value = cfg.generator.get("latent_dim")
    return int(task.latent_dim if value is None else value)


def generator_arch(
    cfg: DictConfig, task: Task, latent_dim: int, condition_scale: list[float]
) -> dict[str, Any]:
    """The checkpoint architecture dict of the configured generator for `task`."""
    g = to_container(cfg.generator)
    common = {
        "latent_dim": int(latent_dim),
        "condition_dim": int(task.condition_dim),
        "image_shape": [int(x) for x in task.image_shape],
        "condition_scale": [float(x) for x in condition_scale],
    }
    if g["kind"] == "mlp":
        return {"kind": "mlp_generator", **common, "hidden": [int(h) for h in g["hidden"]]}
    if g["kind"] == "additive":
        return {
            "kind": "additive_generator",
            **common,
            "hidden": [int(h) for h in g["hidden"]],
            "scene_activation": str(g["scene_activation"]),
        }
    if g["kind"] == "cnn":
        return {
            "kind": "cnn_generator",
            **common,
            "embed_dim": int(g["embed_dim"]),
            "base_channels": int(g["base_channels"]),
            "n_res_blocks": int(g["n_res_blocks"]),
            "n_upsample": int(g["n_upsample"]),
        }
    if g["kind"] == "diffusion":
        return {
            "kind": "diffusion_generator",
            **common,
            "hidden": [int(h) for h in g["hidden"]],
            "steps": int(g["steps"]),
        }
    raise ValueError(
        f"generator.kind={g['kind']!r} is not a known generator (mlp, additive, cnn or diffusion)"
    )


# ---- the stage ---------------------------------------------------------------------------------
def _source_config(cfg: DictConfig) -> DictConfig | None:
    """Config of the generator this one is fine-tuned from (`gan.finetune_from`), or None."""
    source = cfg.gan.get("finetune_from")
    return sibling_config(cfg, str(source)) if source else None


#: generator config entries that configure other stages, not the generator's own training
_NOT_GENERATOR_KEYS = ("quick", "anchor", "gan")


def generator_stage(cfg: DictConfig, latent_dim: int | None = None) -> Stage:
    """The cached stage of the configured generator (latent_dim overrides the config's)."""
    task = make_task(cfg.task)
    gan = {k: to_container(cfg.gan).get(k) for k in _GAN_KEY_FIELDS}
    if float(cfg.gan.get("latent_range_weight") or 0.0) > 0:  # off: the keys of before it existed
        gan["latent_range_weight"] = float(cfg.gan.latent_range_weight)
    source = _source_config(cfg)
    source_key = generator_stage(source).key if source is not None else None
    return make_stage(
        cfg.home,
        task.name,
        "generator",
        dataset_key(cfg),
        task_key(cfg.task),
        # not the preset sizes (`quick`) or the recipes that go with it (`anchor`, `gan`: gan.*
        # holds the values they give)
        {k: v for k, v in to_container(cfg.generator).items() if k not in _NOT_GENERATOR_KEYS},
        gan,
        resolve_latent_dim(cfg, task, latent_dim),
        int(cfg.seed),
        source_key,
    )


def generator_artifact(
    cfg: DictConfig, latent_dim: int | None = None, log_dir: Path | None = None
) -> Path:
    """Folder of the generator artifact, trained first when absent (and announced)."""
    stage = generator_stage(cfg, latent_dim)
    resume = stage.path.with_name(stage.path.name + ".resume")

    def build(tmp: Path) -> None:
        with torch_threads(cfg.gan.get("threads")):
            _build_generator(cfg, tmp, latent_dim, resume, log_dir or tmp)

    path = stage.build(build)
    if resume.exists():
        shutil.rmtree(resume, ignore_errors=True)
    return path


def ensure_generator(
    cfg: DictConfig, latent_dim: int | None = None, log_dir: Path | None = None
) -> nn.Module:
    """The task's generator in eval mode: the task's own if it ships one, else the cached stage.

    The returned module carries `artifact_dir` (its folder; `verify.image_eps=auto` reads
    `assumption1.json` there) and `latent_bound`.
    """
    task = make_task(cfg.task)
    pretrained = task.pretrained_generator()
    if pretrained is not None and latent_dim is None:
        return pretrained
    path = generator_artifact(cfg, latent_dim, log_dir)
    generator = load_module(path / GENERATOR_FILE).to(resolve_device(cfg.device))
    generator.artifact_dir = path
    generator.latent_bound = float(task.latent_bound)
    return generator


def _stage_inputs(cfg: DictConfig, latent_dim: int | None) -> tuple[Task, Any, Any, dict, int]:
    """What every generator build starts from: the task, device, seeded RNG, the image-state
    data with its train / held-out split (both non-empty, checked) and the latent size."""
    task = make_task(cfg.task)
    device = resolve_device(cfg.device)
    rng = seed_everything(int(cfg.seed))
    data = load_generator_data(cfg, task)
    if data["train_index"].numel() == 0 or data["heldout_index"].numel() == 0:
        raise ValueError(
            f"dataset of {data['images'].shape[0]} images leaves an empty train or held-out "
            f"split (gan.heldout_fraction={cfg.gan.heldout_fraction})"
        )
    return task, device, rng, data, resolve_latent_dim(cfg, task, latent_dim)


def _stage_data(task: Task, data: dict) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Images, generator conditions and the train / held-out indices of the stage's dataset."""
    images, conditions = data["images"].float(), task.condition(data["states"].float())
    return images, conditions, data["train_index"], data["heldout_index"]


def _source_generator(cfg: DictConfig, task: Task, dim: int) -> tuple[Path, dict, nn.Module] | None:
    """The stage `gan.finetune_from` names (None: train from scratch): its folder, its
    generator's architecture (checked to fit this task) and the generator, in train mode."""
    source = _source_config(cfg)
    if source is None:
        return None
    src_dir = generator_artifact(source)
    arch = dict(load_checkpoint(src_dir / GENERATOR_FILE)["arch"])
    _check_transfer(arch, task, dim, cfg.gan.finetune_from)
    return src_dir, arch, load_module(src_dir / GENERATOR_FILE, eval_mode=False)


def _build_generator(
    cfg: DictConfig, out: Path, latent_dim: int | None, resume: Path, log_dir: Path
) -> None:
    if str(cfg.generator.kind) == "diffusion":
        _build_diffusion_generator(cfg, out, latent_dim)
        return
    t0 = time.perf_counter()
    task, device, rng, data, dim = _stage_inputs(cfg, latent_dim)
    settings = settings_from(GANSettings, to_container(cfg.gan))
    images, conditions, tr, ho = _stage_data(task, data)
    source = _source_generator(cfg, task, dim)
    if source is not None:
        src_dir, arch, generator = source
        encoder = load_module(src_dir / ENCODER_FILE, eval_mode=False)
        discriminator = load_module(src_dir / DISCRIMINATOR_FILE, eval_mode=False)
        log.info(f"generator: fine-tuning from {cfg.gan.finetune_from} ({src_dir})")
    else:
        scale = condition_scale_for(conditions[tr])
        arch = generator_arch(cfg, task, dim, scale)
        generator = init_generator_(build_module(arch), str(cfg.generator.get("init", "default")))
        encoder = init_orthogonal_(build_module(_encoder_arch(cfg, task, dim, scale)))
        discriminator = init_orthogonal_(build_module(_discriminator_arch(cfg, task, scale)))
    enc_arch = _encoder_arch(cfg, task, dim, arch["condition_scale"])
    disc_arch = _discriminator_arch(cfg, task, arch["condition_scale"])
    generator, encoder, discriminator = (m.to(device) for m in (generator, encoder, discriminator))

    logger = make_logger(cfg.logger, log_dir, "generator", hparams=cfg)
    trainer = CGANTrainer(
        generator,
        discriminator,
        encoder,
        dim,
        float(task.latent_bound),
        settings,
        rng,
        logger=logger,
    )
    x_tr, c_tr = images[tr].to(device), conditions[tr].to(device)
    x_ho, c_ho = images[ho].to(device), conditions[ho].to(device)
    resume.mkdir(parents=True, exist_ok=True)
    history = trainer.fit(
        x_tr,
        c_tr,
        val_images=x_ho,
        val_conditions=c_ho,
        checkpoint_path=resume / TRAIN_STATE_FILE,
        progress=bool(cfg.gan.progress),
    )
    train_seconds = time.perf_counter() - t0

    metrics = heldout_metrics(
        generator,
        encoder,
        x_ho,
        c_ho,
        x_tr.mean(dim=0),
        dim,
        float(task.latent_bound),
        make_generator(int(cfg.seed) + 1),
    )
    metrics.update(
        {
            "task": task.name,
            "latent_dim": dim,
            "latent_bound": float(task.latent_bound),
            "n_train": int(tr.numel()),
            "n_heldout": int(ho.numel()),
            "epochs": len(history),
            "train_seconds": round(train_seconds, 2),
            "dataset_key": data["key"],
            "finetuned_from": cfg.gan.get("finetune_from"),
        }
    )
    log_scalars(logger, {k: v for k, v in metrics.items() if isinstance(v, float)}, 0, "heldout/")
    close_logger(logger)

    save_checkpoint(out / GENERATOR_FILE, generator, arch, metrics=metrics)
    save_checkpoint(out / ENCODER_FILE, encoder, enc_arch)
    save_checkpoint(out / DISCRIMINATOR_FILE, discriminator, disc_arch)
    torch.save(ho.clone(), out / HELDOUT_FILE)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "config.json").write_text(json.dumps(to_container(cfg.gan), indent=2) + "\n")
    write_history_csv(out / HISTORY_FILE, history)
    save_preview(
        out / PREVIEW_FILE,
        generator,
        encoder,
        x_ho,
        c_ho,
        float(task.latent_bound),
        n_states=int(cfg.gan.preview_states),
        n_samples=int(cfg.gan.preview_samples),
        seed=int(cfg.seed),
        title=f"{task.name}: held-out real | g(s, E(o, s)) | g(s, z), z ~ U(box)",
    )


def _build_diffusion_generator(cfg: DictConfig, out: Path, latent_dim: int | None) -> None:
    """The generator ablation (`generator=diffusion`, `spvt_rl.trainers.diffusion`): the same
    data, split and files as the cGAN stage, without an encoder or discriminator."""
    t0 = time.perf_counter()
    task, device, rng, data, dim = _stage_inputs(cfg, latent_dim)
    images, conditions, tr, ho = _stage_data(task, data)
    source = _source_generator(cfg, task, dim)
    if source is not None:
        _, arch, generator = source
    else:
        arch = generator_arch(cfg, task, dim, condition_scale_for(conditions[tr]))
        generator = build_module(arch)
    generator = generator.to(device)
    x_tr, c_tr = images[tr].to(device), conditions[tr].to(device)
    x_ho, c_ho = images[ho].to(device), conditions[ho].to(device)
    history = fit_diffusion(
        generator, x_tr, c_tr, float(task.latent_bound), settings_from(DiffusionSettings, to_container(cfg.gan)),
        rng, val_images=x_ho, val_conditions=c_ho, progress=bool(cfg.gan.progress),
    )  # fmt: skip
    generator.eval()
    metrics = heldout_sample_metrics(
        generator, x_ho, c_ho, float(task.latent_bound), make_generator(int(cfg.seed) + 1)
    )
    metrics.update(
        task=task.name, kind="diffusion", latent_dim=dim, latent_bound=float(task.latent_bound),
        steps=int(generator.steps), n_train=int(tr.numel()), n_heldout=int(ho.numel()),
        epochs=len(history), train_seconds=round(time.perf_counter() - t0, 2),
        dataset_key=data["key"], finetuned_from=cfg.gan.get("finetune_from"),
    )  # fmt: skip
    save_checkpoint(out / GENERATOR_FILE, generator, arch, metrics=metrics)
    torch.save(ho.clone(), out / HELDOUT_FILE)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "config.json").write_text(json.dumps(to_container(cfg.gan), indent=2) + "\n")
    write_history_csv(out / HISTORY_FILE, history)


def _encoder_arch(cfg: DictConfig, task: Task, dim: int, scale: list[float]) -> dict[str, Any]:
    return {
        "kind": "latent_encoder",
        "image_shape": [int(x) for x in task.image_shape],
        "condition_dim": int(task.condition_dim),
        "latent_dim": int(dim),
        "latent_bound": float(task.latent_bound),
        "channels": int(cfg.gan.disc_channels),
        "hidden": int(cfg.gan.disc_hidden),
        "condition_scale": [float(x) for x in scale],
    }


def _discriminator_arch(cfg: DictConfig, task: Task, scale: list[float]) -> dict[str, Any]:
    return {
        "kind": "projection_discriminator",
        "image_shape": [int(x) for x in task.image_shape],
        "condition_dim": int(task.condition_dim),
        "channels": int(cfg.gan.disc_channels),
        "hidden": int(cfg.gan.disc_hidden),
        "condition_scale": [float(x) for x in scale],
    }


def _check_transfer(arch: Mapping[str, Any], task: Task, dim: int, source: str) -> None:
    want = {
        "latent_dim": dim,
        "condition_dim": task.condition_dim,
        "image_shape": list(task.image_shape),
    }
    for key, value in want.items():
        if arch.get(key) != value:
            raise ValueError(
                f"cannot fine-tune {task.name}'s generator from {source}'s: {key} is "
                f"{arch.get(key)} there and {value} here"
            )


def publish_generator(cfg: DictConfig, out_dir: Path) -> Path:
    """Build or reuse the generator stage; copy its metrics and PNG into the run directory
    `out_dir` (the body of `python -m spvt_rl.fit_generator`)."""
    files = (METRICS_FILE, PREVIEW_FILE, HISTORY_FILE)
    published = publish_stage(cfg, out_dir, "generator", generator_artifact, files)
    if published is None:
        return Path(out_dir)
    task, path, seconds = published
    metrics = json.loads((path / METRICS_FILE).read_text())
    if metrics.get("kind") == "diffusion":
        summary = (
            f"held-out L1 of g(s, z) {metrics['heldout_l1_random_z']:.4f} (best of 8 draws "
            f"{metrics['heldout_l1_best_of_samples']:.4f}), pixel range over z "
            f"{metrics['pixel_range_over_z']:.3f}"
        )
    else:
        summary = (
            f"held-out recon MSE {metrics['recon_mse']:.5f}, best-of-{int(metrics['k'])} MSE "
            f"{metrics['best_of_k_mse']:.5f}, mean-image baseline {metrics['mean_image_mse']:.5f}"
        )
    log.info(f"generator {task.name}: {summary} ({seconds:.1f} s) -> {path}")
    return path
