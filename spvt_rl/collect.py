"""`python -m spvt_rl.collect task=lane data.n=20000`: build (or reuse) a task's image-state set.

Renders `data.n` images with the task's MuJoCo camera (or imports `data.source=folder
data.path=DIR`) into the cached `dataset` stage, then copies the preview grid into the run
directory and writes `collect.md` (what, where, how fast).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from omegaconf import DictConfig

from spvt_rl import atomic
from spvt_rl.config import hydra_command
from spvt_rl.data.dataset import PREVIEW_FILE, dataset_stage, ensure_dataset


def run(cfg: DictConfig, out_dir: Path) -> Path:
    """Build or reuse the dataset of `cfg`; returns its folder."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cached = dataset_stage(cfg).is_complete()
    start = time.perf_counter()
    data = ensure_dataset(cfg)
    seconds = time.perf_counter() - start
    if (data.path / PREVIEW_FILE).is_file():
        shutil.copyfile(data.path / PREVIEW_FILE, out_dir / PREVIEW_FILE)
    meta = data.meta
    lines = [
        f"# Dataset: {data.task_name}",
        "",
        f"- folder: `{data.path}`",
        f"- source: {meta.get('source')}, {len(data)} images {data.image_shape}, "
        f"states {', '.join(data.state_names)}",
        f"- this run: {seconds:.1f} s" + (" (reused the cached stage)" if cached else ""),
    ]
    if "frames_per_second" in meta:
        lines.append(
            f"- rendering: {meta['render_seconds']} s, {meta['frames_per_second']} frames/s"
        )
    lines.append(f"- preview: `{PREVIEW_FILE}` (rows: states, columns: omegas)")
    atomic.write_text(out_dir / "collect.md", "\n".join(lines) + "\n")
    info = json.dumps({"path": str(data.path), **meta}, indent=2)
    atomic.write_text(out_dir / "dataset.json", info)
    print(f"[spvt-rl] collect: {len(data)} {data.task_name} images in {data.path}")
    return data.path


main = hydra_command(run)

if __name__ == "__main__":
    main()
