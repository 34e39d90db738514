"""The dataset stage's run-directory files: `collect.md` (what, where, how fast) and
`dataset.json` (the folder and the dataset's metadata)."""

from __future__ import annotations

import json
from pathlib import Path

from spvt_rl import atomic
from spvt_rl.data.dataset import PREVIEW_FILE, ImageStateDataset


def write_collect_report(
    out_dir: Path, data: ImageStateDataset, seconds: float, cached: bool
) -> None:
    """`collect.md` and `dataset.json` for the dataset `data` (built or reused in `seconds`)."""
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
