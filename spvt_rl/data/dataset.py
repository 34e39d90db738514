"""Image-state datasets: the (image, state) pairs a perception generator learns from.

A dataset is a folder holding a TensorDict memmap (`data/`) with

* "image" [N, 1, H, W] uint8, the [-1, 1] image quantised as round((x + 1) * 127.5)
  (float16 for imported float images), exposed as float32 in [-1, 1];
* "state" [N, state_dim] float32, the full task state in SI units (the generator condition is
  derived from it with `Task.condition`);

plus `meta.json` (task name, state names, image shape, source, size, timings) and `preview.png`
(rendered sets: several omegas per state; imported sets: the first images with their states).

Sources (`data.source`):
* `render`: states from `Task.sample_data_states`, one omega per image, the task's MuJoCo camera;
* `folder` (`data.path=DIR`): your simulator's data, `DIR/states.csv` with a `filename` column and
  one column per state name (in the task's user units), images as 8-bit or 16-bit grayscale
  PNG or as NPY arrays [H, W] / [1, H, W] (uint8 0..255 or float in [-1, 1]) at the task's
  image size. Everything is validated; a problem raises a `DatasetError` naming the file/row.

`render_dataset` and `import_folder` write a dataset folder, `load_dataset` reads one,
`dataset_tensors` gives (images, states), `train_heldout_split` a seeded split. The cached stage
built from the config (`ensure_dataset(cfg)`, `<home>/<task>/dataset-<key>`) is
`spvt_rl.artifacts.dataset`; this module takes no config.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure  # no pyplot: the caller's backend stays
from tensordict import TensorDict
from torch import Tensor

from spvt_rl.tasks.base import Task

DATA_DIR = "data"
META_FILE = "meta.json"
PREVIEW_FILE = "preview.png"
STATES_CSV = "states.csv"
FILENAME_COLUMN = "filename"
IMAGE_SUFFIXES = (".png", ".npy")
# data settings that change the dataset's content (the rest: speed, preview, progress bar)
KEY_FIELDS = ("source", "n", "path")  # the `data:` keys in the stage key (artifacts/dataset.py)


class DatasetError(ValueError):
    """A dataset (or a folder to import) is malformed; the message says where and how."""


# ---- encoding ------------------------------------------------------------------------------------
def encode_images(images: Tensor) -> Tensor:
    """Images in [-1, 1] -> uint8 (round((x + 1) * 127.5))."""
    return ((images.clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)


def decode_images(stored: Tensor) -> Tensor:
    """Stored images (uint8 or float16) -> float32 in [-1, 1]."""
    if stored.dtype == torch.uint8:
        return stored.to(torch.float32) * (2.0 / 255.0) - 1.0
    return stored.to(torch.float32)


# ---- the dataset ---------------------------------------------------------------------------------
class ImageStateDataset(torch.utils.data.Dataset):
    """A loaded dataset folder; item i is a TensorDict {"image" [1, H, W], "state" [d]} (float32).

    `images` / `states` give whole (or indexed) float32 tensors; `meta` the JSON metadata.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        meta_path = self.path / META_FILE
        if not meta_path.is_file() or not (self.path / DATA_DIR).is_dir():
            raise DatasetError(f"{self.path} is not a dataset folder (no {META_FILE} / {DATA_DIR})")
        self.meta: dict[str, Any] = json.loads(meta_path.read_text())
        self.td = TensorDict.load_memmap(self.path / DATA_DIR)
        n = int(self.meta["n"])
        if self.td.batch_size != torch.Size([n]):
            raise DatasetError(f"{self.path}: {self.td.batch_size[0]} rows but meta says {n}")

    def __len__(self) -> int:
        return int(self.td.batch_size[0])

    def __getitem__(self, index) -> TensorDict:
        row = self.td[index]
        return TensorDict(
            {"image": decode_images(row["image"]), "state": row["state"].to(torch.float32)},
            batch_size=row.batch_size,
        )

    @property
    def task_name(self) -> str:
        return str(self.meta["task"])

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(self.meta["state_names"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return tuple(int(x) for x in self.meta["image_shape"])  # type: ignore[return-value]

    def images(self, index=None) -> Tensor:
        """Images [N, 1, H, W] float32 in [-1, 1] (all, or `index`)."""
        stored = self.td["image"] if index is None else self.td["image"][index]
        return decode_images(torch.as_tensor(stored))

    def states(self, index=None) -> Tensor:
        """States [N, state_dim] float32 (SI)."""
        stored = self.td["state"] if index is None else self.td["state"][index]
        return torch.as_tensor(stored).to(torch.float32)

    def conditions(self, task: Task, index=None) -> Tensor:
        """Generator conditions `task.condition(states)`."""
        return task.condition(self.states(index))

    def split(self, heldout_fraction: float, seed: int) -> tuple[Tensor, Tensor]:
        """Seeded (train, held-out) index tensors; see `train_heldout_split`."""
        return train_heldout_split(len(self), heldout_fraction, seed)

    def __repr__(self) -> str:
        return (
            f"ImageStateDataset({self.task_name!r}, n={len(self)}, "
            f"image_shape={self.image_shape}, source={self.meta.get('source')!r}, {self.path})"
        )


def load_dataset(path: str | Path) -> ImageStateDataset:
    return ImageStateDataset(path)


def dataset_tensors(data: ImageStateDataset) -> tuple[Tensor, Tensor]:
    """(images [N, 1, H, W] float32 in [-1, 1], states [N, state_dim] float32)."""
    return data.images(), data.states()


def train_heldout_split(n: int, heldout_fraction: float, seed: int) -> tuple[Tensor, Tensor]:
    """A seeded random split of range(n): (train indices, held-out indices), both sorted.

    The held-out part has round(heldout_fraction * n) elements (at least 1 when the fraction is
    positive and n >= 2); both parts are disjoint and cover range(n).
    """
    if not 0.0 <= heldout_fraction < 1.0:
        raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
    if n < 1:
        raise ValueError(f"cannot split an empty dataset (n={n})")
    k = round(heldout_fraction * n)
    if heldout_fraction > 0 and n >= 2:
        k = min(max(k, 1), n - 1)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed) + 7919))
    return perm[k:].sort().values, perm[:k].sort().values


# ---- writing -----------------------------------------------------------------------------------
def write_dataset(
    out: Path,
    task: Task,
    images: Tensor,
    states: Tensor,
    meta: Mapping[str, Any],
    image_dtype: torch.dtype = torch.uint8,
) -> None:
    """Store images in [-1, 1] and states as a dataset folder at `out` (must be empty)."""
    stored = encode_images(images) if image_dtype == torch.uint8 else images.to(image_dtype)
    _memmap(out, stored, states.to(torch.float32))
    _write_meta(out, task, len(states), image_dtype, meta)


def _memmap(out: Path, images: Tensor, states: Tensor) -> TensorDict:
    td = TensorDict({"image": images, "state": states}, batch_size=[images.shape[0]])
    return td.memmap_(prefix=out / DATA_DIR)


def _write_meta(out: Path, task: Task, n: int, image_dtype: torch.dtype, meta: Mapping) -> None:
    full = {
        "task": task.name,
        "n": int(n),
        "state_names": list(task.state_names),
        "image_shape": list(task.image_shape),
        "image_encoding": "uint8 round((x + 1) * 127.5)"
        if image_dtype == torch.uint8
        else str(image_dtype),
        **meta,
    }
    (out / META_FILE).write_text(json.dumps(full, indent=2) + "\n")


def render_dataset(
    out: Path,
    task: Task,
    n: int,
    generator: torch.Generator,
    *,
    batch: int = 256,
    progress: bool = True,
    preview: tuple[int, int] = (6, 6),
) -> dict[str, Any]:
    """Render n (image, state) pairs with the task's camera into `out`; returns timing info."""
    from tqdm.auto import tqdm

    if n < 1:
        raise ValueError(f"data.n must be >= 1, got {n}")
    camera = task.make_camera()
    try:
        states = task.sample_data_states(n, generator).to(torch.float32)
        # all omegas up front: the content does not depend on the batch size
        omegas = camera.sample_omega(n, generator)
        images = torch.zeros(n, *task.image_shape, dtype=torch.uint8)
        td = _memmap(out, images, states)
        start = time.perf_counter()
        bar = tqdm(total=n, unit="frame", desc=f"render {task.name}", disable=not progress)
        for a in range(0, n, batch):
            b = min(n, a + batch)
            td["image"][a:b] = encode_images(camera.render(states[a:b], omega=omegas[a:b]))
            bar.update(b - a)
            bar.set_postfix(fps=f"{b / max(time.perf_counter() - start, 1e-9):.0f}")
        bar.close()
        seconds = time.perf_counter() - start
        rows, cols = preview
        save_render_preview(out / PREVIEW_FILE, task, camera, states, rows, cols, generator)
    finally:
        camera.close()
    info = {"render_seconds": round(seconds, 3), "frames_per_second": round(n / seconds, 1)}
    _write_meta(out, task, n, torch.uint8, {"source": "render", **info})
    return info


# ---- importing a folder -----------------------------------------------------------------------
def import_folder(
    out: Path, task: Task, folder: str | Path, *, preview: tuple[int, int] = (6, 6)
) -> dict[str, Any]:
    """Validate and import `folder` (states.csv + images) into `out`; see the module doc."""
    folder = Path(folder)
    files, states = read_states_csv(folder, task)
    images, dtype = read_images(folder, files, task.image_shape)
    states = task.from_user_units(states)
    if not bool(torch.isfinite(states).all()):
        raise DatasetError(f"{folder / STATES_CSV}: states are not finite after unit conversion")
    check = getattr(task, "check_states", None)  # task-specific rules (lane: one-hot town)
    if check is not None:
        try:
            check(states)
        except ValueError as err:
            raise DatasetError(f"{folder / STATES_CSV}: {err}") from None
    stored = encode_images(images) if dtype == torch.uint8 else images.to(torch.float16)
    _memmap(out, stored, states.to(torch.float32))
    info = {"source": "folder", "folder": str(folder.resolve()), "files": len(files)}
    _write_meta(out, task, len(files), dtype, info)
    rows, cols = preview
    save_image_grid(out / PREVIEW_FILE, task, decode_images(stored), states, rows * cols, cols)
    return info


def read_states_csv(folder: Path, task: Task) -> tuple[list[str], Tensor]:
    """(file names, states [N, state_dim] in user units) from `folder/states.csv`."""
    path = folder / STATES_CSV
    if not folder.is_dir():
        raise DatasetError(f"data.path {folder} is not a directory")
    if not path.is_file():
        raise DatasetError(
            f"{path} not found: a folder dataset needs a {STATES_CSV} with a "
            f"'{FILENAME_COLUMN}' column and the columns {', '.join(task.state_names)}"
        )
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        need = [FILENAME_COLUMN, *task.state_names]
        missing = [c for c in need if c not in header]
        extra = [c for c in header if c not in need]
        if missing or extra:
            raise DatasetError(
                f"{path}: columns must be {need} (task {task.name!r}); "
                + (f"missing {missing}" if missing else "")
                + ("; " if missing and extra else "")
                + (f"unexpected {extra}" if extra else "")
            )
        files: list[str] = []
        rows: list[list[float]] = []
        for line, raw in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
            name = row[FILENAME_COLUMN]
            if not name:
                raise DatasetError(f"{path}:{line}: empty {FILENAME_COLUMN}")
            values = []
            for col in task.state_names:
                try:
                    value = float(row[col])
                except ValueError:
                    raise DatasetError(
                        f"{path}:{line}: column {col!r} is not a number: {row[col]!r}"
                    ) from None
                if not math.isfinite(value):
                    raise DatasetError(
                        f"{path}:{line}: column {col!r} is {row[col]!r} (not finite)"
                    )
                values.append(value)
            files.append(name)
            rows.append(values)
    if not files:
        raise DatasetError(f"{path} has a header but no rows")
    dupes = sorted({f for f in files if files.count(f) > 1}) if len(set(files)) < len(files) else []
    if dupes:
        raise DatasetError(f"{path}: file names listed more than once: {dupes[:5]}")
    return files, torch.tensor(rows, dtype=torch.float64)


def read_images(
    folder: Path, files: Sequence[str], image_shape: Sequence[int]
) -> tuple[Tensor, torch.dtype]:
    """Images [N, 1, H, W] float32 in [-1, 1] and the storage dtype (uint8 for 8-bit sources)."""
    missing = [f for f in files if not (folder / f).is_file()]
    if missing:
        raise DatasetError(
            f"{len(missing)} image file(s) listed in {folder / STATES_CSV} do not exist, e.g. "
            f"{missing[:5]}"
        )
    _, h, w = (int(x) for x in image_shape)
    out = torch.empty(len(files), 1, h, w)
    exact_8bit = True
    for i, name in enumerate(files):
        array, is_8bit = _read_image(folder / name, (h, w))
        exact_8bit &= is_8bit
        out[i, 0] = torch.from_numpy(array)
    return out, (torch.uint8 if exact_8bit else torch.float16)


def _read_image(path: Path, size: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """One grayscale image as float32 [H, W] in [-1, 1]; True when it was 8-bit."""
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise DatasetError(f"{path}: unsupported image type {suffix!r} (use .png or .npy)")
    if suffix == ".png":
        from PIL import Image

        with Image.open(path) as img:
            mode = img.mode
            if mode not in ("L", "I;16", "I;16B", "I"):
                raise DatasetError(
                    f"{path}: PNG mode {mode!r} has {len(img.getbands())} channels; images must "
                    f"be single-channel grayscale (convert them, e.g. Image.convert('L'))"
                )
            array = np.asarray(img)
        if array.shape != size:
            raise DatasetError(
                f"{path}: image is {array.shape[0]}x{array.shape[1]}, expected {size[0]}x{size[1]}"
            )
        if mode == "L":
            return array.astype(np.float32) * (2.0 / 255.0) - 1.0, True
        return array.astype(np.float32) * (2.0 / 65535.0) - 1.0, False
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from None
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise DatasetError(
            f"{path}: array shape {array.shape}; expected [H, W] or [1, H, W] grayscale "
            f"(a channel axis of 3 means colour: convert to grayscale)"
        )
    if array.shape != size:
        raise DatasetError(
            f"{path}: image is {array.shape[0]}x{array.shape[1]}, expected {size[0]}x{size[1]}"
        )
    if array.dtype == np.uint8:
        return array.astype(np.float32) * (2.0 / 255.0) - 1.0, True
    if not np.issubdtype(array.dtype, np.floating):
        raise DatasetError(f"{path}: dtype {array.dtype}; use uint8 (0..255) or float in [-1, 1]")
    if not np.isfinite(array).all():
        raise DatasetError(f"{path}: image contains NaN or inf")
    if array.min() < -1.0 or array.max() > 1.0:
        raise DatasetError(
            f"{path}: float image values in [{array.min():.3g}, {array.max():.3g}]; expected [-1, 1]"
        )
    return array.astype(np.float32), False


# ---- previews ----------------------------------------------------------------------------------
def _state_label(task: Task, state: Tensor) -> str:
    shown = [(n, float(v)) for n, v in zip(task.state_names, state) if not n.startswith("town_")]
    label = ", ".join(f"{n}={v:.2f}" for n, v in shown[:6])
    towns = [n for n, v in zip(task.state_names, state) if n.startswith("town_") and v > 0.5]
    return label + (f", {towns[0]}" if towns else "")


def save_render_preview(
    path: Path,
    task: Task,
    camera,
    states: Tensor,
    rows: int,
    cols: int,
    generator: torch.Generator,
    view_height: int = 120,
) -> None:
    """PNG grid: per state (row) and omega (column) the camera's colour view and, below it, the
    grayscale dataset image it becomes."""
    rows = max(1, min(rows, len(states)))
    pick = torch.linspace(0, len(states) - 1, rows).round().long()
    chosen = states[pick]
    if chosen.shape[1] >= 1 and task.state_names[0] == "d":
        chosen = chosen[chosen[:, 0].argsort()]
    _, h, w = task.image_shape
    size = (view_height, round(view_height * w / h))
    grid = chosen.repeat_interleave(cols, dim=0)
    omega = camera.sample_omega(len(grid), generator)
    views = camera.render_rgb(grid, omega, size=size)
    small = camera.render(grid, omega=omega)
    fig = Figure(figsize=(1.6 * cols * w / h, 2.0 * rows * 1.6))
    axes = fig.subplots(
        2 * rows, cols, squeeze=False, gridspec_kw={"height_ratios": [3, 1.5] * rows}
    )
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            axes[2 * r, c].imshow(views[k])
            axes[2 * r + 1, c].imshow(
                small[k, 0].numpy(), cmap="gray", vmin=-1, vmax=1, interpolation="nearest"
            )
            for ax in (axes[2 * r, c], axes[2 * r + 1, c]):
                ax.set_xticks([])
                ax.set_yticks([])
        axes[2 * r, 0].set_ylabel(f"state {r}", fontsize=7)
        axes[2 * r + 1, 0].set_ylabel(f"{h}x{w}", fontsize=7)
        axes[2 * r, cols // 2].set_title(_state_label(task, chosen[r]), fontsize=7)
    fig.suptitle(f"{task.name}: rows = states, columns = perceptual environments omega", fontsize=8)
    fig.tight_layout(pad=0.3, h_pad=0.2, w_pad=0.2, rect=(0, 0, 1, 1 - 0.3 / fig.get_figheight()))
    fig.savefig(path, dpi=100)


def save_image_grid(
    path: Path, task: Task, images: Tensor, states: Tensor, count: int, cols: int
) -> None:
    """PNG grid of the first `count` images with their states (imported datasets)."""
    count = max(1, min(count, len(images)))
    cols = max(1, min(cols, count))
    rows = math.ceil(count / cols)
    _, h, w = task.image_shape
    fig = Figure(figsize=(1.8 * cols * max(1.0, w / h), 2.0 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if k < count:
            ax.imshow(images[k, 0].numpy(), cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
            ax.set_title(_state_label(task, states[k]), fontsize=6)
        else:
            ax.axis("off")
    fig.suptitle(f"{task.name}: imported images", fontsize=8)
    fig.tight_layout(pad=0.3)
    fig.savefig(path, dpi=100)
