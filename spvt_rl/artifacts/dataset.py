"""The cached `dataset` stage in a run directory (its key and build live in
`spvt_rl.data.dataset`): build or reuse it, copy its preview grid, write `collect.md`."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.data.dataset import PREVIEW_FILE, dataset_stage, ensure_dataset
from spvt_rl.reports.dataset import write_collect_report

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
