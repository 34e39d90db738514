"""Image-state datasets: rendered and cached, imported from folders (and every error), split."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from spvt_rl import collect
from spvt_rl.artifacts.dataset import dataset_key, ensure_dataset
from spvt_rl.config import compose
from spvt_rl.data.dataset import (
    DatasetError,
    dataset_tensors,
    decode_images,
    encode_images,
    import_folder,
    train_heldout_split,
)
from spvt_rl.tasks import make_task

SMALL = ["preset=smoke", "data.preview_states=2", "data.preview_omegas=2", "data.progress=false"]


def _cfg(home, *overrides):
    return compose([*SMALL, f"home={home}", *overrides])


@pytest.fixture(scope="module")
def taxi_set(tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    cfg = _cfg(home, "task=taxi", "data.n=12")
    return cfg, ensure_dataset(cfg)


def test_rendered_dataset_contents(taxi_set):
    cfg, data = taxi_set
    task = make_task(cfg.task)
    images, states = dataset_tensors(data)
    assert images.shape == (12, 1, 8, 16) and images.dtype == torch.float32
    assert images.min() >= -1 and images.max() <= 1 and images.std() > 0.05
    assert states.shape == (12, 2)
    assert states[:, 0].abs().max() <= 10 and states[:, 1].abs().max() <= 0.5
    assert (data.path / "preview.png").stat().st_size > 1000
    meta = json.loads((data.path / "meta.json").read_text())
    assert meta["task"] == "taxi" and meta["state_names"] == ["d", "psi"] and meta["n"] == 12
    assert meta["frames_per_second"] > 0
    item = data[3]
    assert torch.equal(item["image"], images[3]) and torch.equal(item["state"], states[3])
    assert torch.equal(data.conditions(task), task.condition(states))
    assert data.td["image"].dtype == torch.uint8  # stored compactly


def test_dataset_stage_is_cached_and_keyed(taxi_set, spvt_log):
    cfg, data = taxi_set
    again = ensure_dataset(cfg)
    assert "reusing cached artifact" in spvt_log.text
    assert again.path == data.path and torch.equal(again.images(), data.images())
    home = cfg.home
    assert dataset_key(_cfg(home, "task=taxi", "data.n=13")) != dataset_key(cfg)
    assert dataset_key(_cfg(home, "task=taxi", "data.n=12", "seed=1")) != dataset_key(cfg)
    assert dataset_key(_cfg(home, "task=taxi", "data.n=12", "data.batch=3")) == dataset_key(cfg)


def test_rendering_is_reproducible(taxi_set, tmp_path):
    _, data = taxi_set
    other = ensure_dataset(_cfg(tmp_path, "task=taxi", "data.n=12", "data.batch=5"))
    assert torch.equal(other.states(), data.states())
    assert (other.images() - data.images()).abs().max() <= 2.0 / 255 + 1e-6


def test_lane_dataset_covers_the_towns_and_collect_writes_its_files(tmp_path):
    cfg = _cfg(tmp_path / "home", "task=lane", "data.n=16")
    out = tmp_path / "run"
    path = collect.run(cfg, out)
    data = ensure_dataset(cfg)
    assert path == data.path
    towns = data.states()[:, 2:].argmax(1)
    assert len(set(towns.tolist())) >= 3
    assert (out / "preview.png").is_file() and (out / "collect.md").is_file()
    assert json.loads((out / "dataset.json").read_text())["n"] == 16
    assert "frames/s" in (out / "collect.md").read_text()


def test_split_is_seeded_disjoint_and_complete():
    train, held = train_heldout_split(100, 0.1, seed=3)
    assert len(held) == 10 and len(train) == 90
    assert torch.equal(torch.cat([train, held]).sort().values, torch.arange(100))
    again, _ = train_heldout_split(100, 0.1, seed=3)
    other, _ = train_heldout_split(100, 0.1, seed=4)
    assert torch.equal(train, again) and not torch.equal(train, other)
    assert len(train_heldout_split(5, 0.01, seed=0)[1]) == 1
    assert len(train_heldout_split(5, 0.0, seed=0)[1]) == 0
    with pytest.raises(ValueError, match="heldout_fraction"):
        train_heldout_split(10, 1.0, seed=0)


def test_encoding_round_trip():
    x = torch.linspace(-1, 1, 511)
    assert (decode_images(encode_images(x)) - x).abs().max() <= 1 / 255 + 1e-6
    assert encode_images(torch.tensor([-3.0, 3.0])).tolist() == [0, 255]


# ---- folder import ---------------------------------------------------------------------------
def _write_folder(folder, images, states, names, kind="png", columns=None):
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for i, img in enumerate(images):
        if kind == "png":
            name = f"img_{i:03d}.png"
            Image.fromarray(encode_images(img[0]).numpy(), mode="L").save(folder / name)
        elif kind == "npy_float":
            name = f"img_{i:03d}.npy"
            np.save(folder / name, img[0].numpy())
        else:
            name = f"img_{i:03d}.npy"
            np.save(folder / name, encode_images(img).numpy())  # [1, H, W] uint8
        files.append(name)
    columns = columns or ["filename", *names]
    with (folder / "states.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for f, s in zip(files, states.tolist()):
            w.writerow([f, *s][: len(columns)])
    return files


@pytest.mark.parametrize("kind", ["png", "npy_float", "npy_uint8"])
def test_folder_import_round_trip(taxi_set, tmp_path, kind):
    _, data = taxi_set
    images, states = dataset_tensors(data)
    folder = tmp_path / "sim"
    _write_folder(folder, images, states, ["d", "psi"], kind=kind)
    imp_cfg = _cfg(tmp_path / "home", "task=taxi", "data.source=folder", f"data.path={folder}")
    imported = ensure_dataset(imp_cfg)
    assert imported.meta["source"] == "folder" and len(imported) == 12
    assert torch.allclose(imported.states(), states, atol=1e-6)
    tol = 1e-3 if kind == "npy_float" else 1e-6  # float16 storage vs exact 8-bit
    assert (imported.images() - images).abs().max() <= tol
    assert (imported.path / "preview.png").is_file()
    # editing a file changes the stage key (the data are re-imported)
    key = dataset_key(imp_cfg)
    first = sorted(folder.glob("img_*"))[0]
    os.utime(first, ns=(first.stat().st_atime_ns, first.stat().st_mtime_ns + 10**9))
    assert dataset_key(imp_cfg) != key


@pytest.fixture
def folder_case(taxi_set, tmp_path):
    _, data = taxi_set
    images, states = dataset_tensors(data)
    folder = tmp_path / "case"
    _write_folder(folder, images[:3], states[:3], ["d", "psi"])
    return make_task({"name": "taxi"}), folder, images[:3], states[:3]


def _import(task, folder, tmp_path):
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return import_folder(out, task, folder, preview=(1, 2))


def _rewrite_csv(folder, rows):
    with (folder / "states.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)


@pytest.mark.parametrize(
    "breakage, message",
    [
        ("no_csv", "states.csv not found"),
        ("missing_column", r"missing \['psi'\]"),
        ("extra_column", r"unexpected \['speed'\]"),
        ("not_a_number", "is not a number"),
        ("nan_state", "not finite"),
        ("missing_file", "do not exist"),
        ("wrong_size", "expected 8x16"),
        ("rgb_png", "single-channel grayscale"),
        ("npy_colour", "convert to grayscale"),
        ("npy_range", r"expected \[-1, 1\]"),
        ("npy_nan", "NaN"),
        ("empty_csv", "no rows"),
        ("duplicate", "more than once"),
        ("suffix", "unsupported image type"),
        ("not_a_dir", "not a directory"),
    ],
)
def test_folder_import_errors(folder_case, tmp_path, breakage, message):
    task, folder, _, states = folder_case
    header = ["filename", "d", "psi"]
    rows = [[f"img_{i:03d}.png", *map(str, s)] for i, s in enumerate(states.tolist())]
    if breakage == "no_csv":
        (folder / "states.csv").unlink()
    elif breakage == "missing_column":
        _rewrite_csv(folder, [header[:2], *[r[:2] for r in rows]])
    elif breakage == "extra_column":
        _rewrite_csv(folder, [[*header, "speed"], *[[*r, "5"] for r in rows]])
    elif breakage == "not_a_number":
        rows[1][1] = "left"
        _rewrite_csv(folder, [header, *rows])
    elif breakage == "nan_state":
        rows[2][2] = "nan"
        _rewrite_csv(folder, [header, *rows])
    elif breakage == "missing_file":
        (folder / "img_001.png").unlink()
    elif breakage == "wrong_size":
        Image.fromarray(np.zeros((16, 32), dtype=np.uint8), mode="L").save(folder / "img_000.png")
    elif breakage == "rgb_png":
        Image.fromarray(np.zeros((8, 16, 3), dtype=np.uint8), mode="RGB").save(folder / "img_0.png")
        rows[0][0] = "img_0.png"
        _rewrite_csv(folder, [header, *rows])
    elif breakage in ("npy_colour", "npy_range", "npy_nan"):
        array = {
            "npy_colour": np.zeros((3, 8, 16), dtype=np.float32),
            "npy_range": np.full((8, 16), 2.0, dtype=np.float32),
            "npy_nan": np.full((8, 16), np.nan, dtype=np.float32),
        }[breakage]
        np.save(folder / "x.npy", array)
        rows[0][0] = "x.npy"
        _rewrite_csv(folder, [header, *rows])
    elif breakage == "empty_csv":
        _rewrite_csv(folder, [header])
    elif breakage == "duplicate":
        rows[1][0] = rows[0][0]
        _rewrite_csv(folder, [header, *rows])
    elif breakage == "suffix":
        (folder / "img.jpg").write_bytes(b"not really")
        rows[0][0] = "img.jpg"
        _rewrite_csv(folder, [header, *rows])
    elif breakage == "not_a_dir":
        folder = folder / "img_000.png"
    with pytest.raises(DatasetError, match=message):
        _import(task, folder, tmp_path)


def test_config_errors(tmp_path):
    with pytest.raises(ValueError, match=r"data\.path"):
        ensure_dataset(_cfg(tmp_path, "task=taxi", "data.source=folder"))
    with pytest.raises(ValueError, match=r"data\.source"):
        ensure_dataset(_cfg(tmp_path, "task=taxi", "data.source=web"))
    with pytest.raises(ValueError, match=r"data\.n"):
        ensure_dataset(_cfg(tmp_path, "task=taxi", "data.n=0"))


def test_lane_import_needs_a_one_hot_town(tmp_path):
    task = make_task({"name": "lane"})
    images = torch.zeros(2, 1, 8, 16)
    states = torch.tensor([[0.1, 0.0, 1, 0, 0, 0], [0.2, 0.0, 0, 0.5, 0.5, 0]])
    folder = tmp_path / "lane"
    _write_folder(folder, images, states, list(task.state_names))
    with pytest.raises(DatasetError, match="one-hot"):
        _import(task, folder, tmp_path)
    _write_folder(folder, images, states[:1], list(task.state_names))
    assert _import(task, folder, tmp_path)["files"] == 1
