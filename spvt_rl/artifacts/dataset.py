"""The cached `dataset` stage: its key (the task, the `data:` section, the seed, or an imported
folder's fingerprint), its build (render with the task's camera or import a folder, through
`spvt_rl.data.dataset`), and its description in a run directory (`publish_dataset`: the preview
grid and `collect.md`)."""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from spvt_rl.config import to_container
from spvt_rl.data.dataset import (
    IMAGE_SUFFIXES,
    KEY_FIELDS,
    PREVIEW_FILE,
    STATES_CSV,
    DatasetError,
    ImageStateDataset,
    import_folder,
    load_dataset,
    render_dataset,
)
from spvt_rl.reports.dataset import write_collect_report
from spvt_rl.stages import Stage, make_stage, task_key
from spvt_rl.tasks import make_task

log = logging.getLogger(__name__)


def publish_dataset(cfg: DictConfig, out_dir: Path) -> Path:
    """Build or reuse the dataset of `cfg` and describe it in the run directory `out_dir` (the
    body of `python -m spvt_rl.collect`); returns the dataset's folder."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cached = dataset_stage(cfg).is_complete()
    start = time.perf_counter()
    data = ensure_dataset(cfg)
    seconds = time.perf_counter() - start
    if (data.path / PREVIEW_FILE).is_file():
        shutil.copyfile(data.path / PREVIEW_FILE, out_dir / PREVIEW_FILE)
    write_collect_report(out_dir, data, seconds, cached)
    log.info(f"collect: {len(data)} {data.task_name} images in {data.path}")
    return data.path


# ---- the stage: key, build, load ---------------------------------------------------------
def data_settings(cfg) -> dict[str, Any]:
    """The resolved `data` section, validated."""
    data = dict(to_container(cfg.data))
    source = data.get("source", "render")
    if source not in ("render", "folder"):
        raise ValueError(f"data.source must be 'render' or 'folder', got {source!r}")
    if source == "folder" and not data.get("path"):
        raise ValueError("data.source=folder needs data.path=DIR (states.csv + images)")
    if source == "render" and (data.get("n") is None or int(data["n"]) < 1):
        raise ValueError(f"data.n must be a positive number of images, got {data.get('n')!r}")
    return data


def _folder_fingerprint(folder: Path) -> str:
    """Hash of states.csv and the (name, size, mtime) of every file beside it."""
    h = hashlib.sha256()
    csv_path = folder / STATES_CSV
    if csv_path.is_file():
        h.update(csv_path.read_bytes())
    if folder.is_dir():
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
                st = p.stat()
                h.update(f"{p.relative_to(folder)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def dataset_stage(cfg) -> Stage:
    """The cached `dataset` stage for this config."""
    data = data_settings(cfg)
    key = {k: data.get(k) for k in KEY_FIELDS}
    if data["source"] == "folder":
        folder = Path(str(data["path"])).expanduser().resolve()
        key.update(n=None, path=str(folder), fingerprint=_folder_fingerprint(folder))
    else:
        key.update(n=int(data["n"]), path=None)
    task_cfg = task_key(cfg.task)
    return make_stage(cfg.home, str(task_cfg["name"]), "dataset", task_cfg, key, int(cfg.seed))


def dataset_key(cfg) -> str:
    """The key of the dataset stage (downstream stages hash it into theirs)."""
    return dataset_stage(cfg).key


def ensure_dataset(cfg, *, force: bool = False) -> ImageStateDataset:
    """Build (once) and load the dataset of `cfg` (`cfg.task`, `cfg.data`, `cfg.seed`)."""
    data = data_settings(cfg)
    stage = dataset_stage(cfg)
    task = make_task(cfg.task)
    preview = (int(data.get("preview_states", 6)), int(data.get("preview_omegas", 6)))

    def build(out: Path) -> None:
        if data["source"] == "folder":
            import_folder(out, task, Path(str(data["path"])).expanduser(), preview=preview)
        else:
            # the stream depends on the whole stage key, so datasets of different sizes or
            # tasks never share images
            gen = torch.Generator().manual_seed(int(stage.key, 16) % (2**63))
            render_dataset(
                out,
                task,
                int(data["n"]),
                gen,
                batch=int(data.get("batch", 256)),
                progress=bool(data.get("progress", True)),
                preview=preview,
            )

    path = stage.build(build, force=force)
    dataset = load_dataset(path)
    if dataset.task_name != task.name or dataset.image_shape != tuple(task.image_shape):
        raise DatasetError(f"{path} holds {dataset!r}, not a {task.name} dataset")
    return dataset


def imitation_data_config(cfg: DictConfig) -> DictConfig:
    """The dataset config whose images the imitation anchor trains on.

    From scratch: `data.n = pretrain.n` (the generator's own dataset when the sizes agree).
    Fine-tuning (`pretrain.finetune_from`, the few-shot tasks): the task's own dataset.
    """
    if cfg.pretrain.get("finetune_from"):
        return cfg
    data_cfg = cfg.copy()
    OmegaConf.set_struct(data_cfg, False)
    OmegaConf.update(data_cfg, "data.n", int(cfg.pretrain.n), merge=True)
    return data_cfg
