"""Bad input, every command (issue 13): each ends early with an error that names the problem.

Unknown task, missing / unreadable / mismatched checkpoints, NaN and out-of-range initial
states, a controller whose output is not bounded to the action range, images and networks of
the wrong shape. Every case fails before any heavy work (no training, no bound pass), so the
whole module takes seconds. Commands run in-process: the Hydra entry points (`main`, for
errors Hydra itself reports) and the `run(cfg, out_dir)` functions behind them.
"""

from __future__ import annotations

import csv
import importlib
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from spvt_rl.config import compose
from spvt_rl.data.dataset import DatasetError
from spvt_rl.models.checkpoint import register_architecture, save_checkpoint
from spvt_rl.models.controller import MLPController
from spvt_rl.models.generator import MLPGenerator
from spvt_rl.tasks import make_task
from spvt_rl.verify.states import load_initial_states

pytestmark = pytest.mark.usefixtures("one_torch_thread")

COMMANDS = {
    "verify": "spvt_rl.verify",
    "train": "spvt_rl.train",
    "evaluate": "spvt_rl.evaluate",
    "pretrain": "spvt_rl.pretrain",
    "fit_generator": "spvt_rl.fit_generator",
    "invert": "spvt_rl.invert",
    "collect": "spvt_rl.collect",
    "pipeline": "spvt_rl.pipeline",
}


def _run_function(command: str):
    module = importlib.import_module(COMMANDS[command])
    if command == "verify":
        from spvt_rl.verify.command import run

        return run
    return module.run


def _entry_point(command: str):
    name = COMMANDS[command] + (".__main__" if command == "verify" else "")
    return importlib.import_module(name).main


# ---- unknown task --------------------------------------------------------------------------------
@pytest.mark.parametrize("command", COMMANDS)
def test_unknown_task_on_the_command_line(command, tmp_path, monkeypatch, capsys):
    """`python -m spvt_rl.<command> task=no_such_task`: Hydra lists the tasks there are."""
    argv = [command, "task=no_such_task", f"hydra.run.dir={tmp_path}", f"home={tmp_path}"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        _entry_point(command)()
    assert exit_info.value.code != 0
    err = capsys.readouterr().err
    assert "Could not find 'task/no_such_task'" in err and "carla_ref" in err and "lane" in err


@pytest.mark.parametrize("command", COMMANDS)
def test_unknown_task_name_in_the_config(command, tmp_path):
    """A task config whose `name` is no task (e.g. a hand-written task file) names the known ones."""
    cfg = compose(["task=taxi", "preset=smoke", "task.name=no_such_task", f"home={tmp_path}"])
    with pytest.raises(ValueError, match=r"unknown task 'no_such_task'; known tasks: carla_ref"):
        _run_function(command)(cfg, tmp_path / "out")


# ---- checkpoints ---------------------------------------------------------------------------------
class _Unbounded(nn.Module):
    """A user's own controller without a final tanh: the output can be any number."""

    def __init__(self, image_shape, action_dim) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(int(np.prod(image_shape)), action_dim))

    def forward(self, image):
        return self.net(image)


register_architecture("test_unbounded_controller", _Unbounded)


def _lane_controller_arch(**changes) -> dict:
    arch = {"kind": "mlp_controller", "image_shape": [1, 8, 16], "action_dim": 1}
    arch["hidden"] = [128, 64, 32, 8]
    arch.update(changes)
    return arch


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, Path]:
    """One file per kind of bad controller checkpoint (for 8x16 images, one action)."""
    d = tmp_path_factory.mktemp("bad-files")
    files = {"missing": d / "missing.pt", "text": d / "bad.pt", "pickle": d / "code.pt"}
    files["text"].write_text("not a checkpoint\n")
    torch.save({"x": _Unbounded((1, 2, 2), 1)}, files["pickle"])  # a pickled module, not weights
    files["tensor"] = d / "tensor.pt"
    torch.save(torch.zeros(3), files["tensor"])
    # a generator's weights where a controller is expected (a bare state dict)
    files["generator_weights"] = d / "generator_weights.pt"
    torch.save(
        MLPGenerator(10, 2, (1, 8, 16), hidden=(16,)).state_dict(), files["generator_weights"]
    )
    # a self-describing checkpoint whose weights do not fit its architecture
    files["mismatch"] = d / "mismatch.pt"
    small = MLPController((1, 8, 16), 1, hidden=(8,))
    save_checkpoint(files["mismatch"], small, _lane_controller_arch(hidden=[16]))
    # a controller trained on 4x4 images
    files["other_images"] = d / "other_images.pt"
    arch = _lane_controller_arch(image_shape=[1, 4, 4], hidden=[8])
    save_checkpoint(files["other_images"], MLPController((1, 4, 4), 1, hidden=(8,)), arch)
    files["unbounded"] = d / "unbounded.pt"
    arch = {"kind": "test_unbounded_controller", "image_shape": [1, 8, 16], "action_dim": 1}
    save_checkpoint(files["unbounded"], _Unbounded((1, 8, 16), 1), arch)
    return files


# (file kind, error type, message pattern); every message names the file
CHECKPOINT_CASES = [
    ("missing", FileNotFoundError, r"controller checkpoint not found: .*missing\.pt"),
    ("text", ValueError, r"bad\.pt is not a readable controller checkpoint: expected a file "),
    ("pickle", ValueError, r"code\.pt is not a readable controller checkpoint.*refused"),
    ("tensor", ValueError, r"tensor\.pt is not a controller checkpoint: expected a dict"),
    (
        "generator_weights",
        ValueError,
        r"generator_weights\.pt does not match the expected architecture .*mlp_controller.*"
        r"missing .*network\.0\.weight.*unexpected .*model\.0\.weight.*Expected network\.0\.weight"
        r" \[\d+, 128\].*the file holds",
    ),
    (
        "mismatch",
        ValueError,
        r"mismatch\.pt does not match the expected architecture .*different shapes: "
        r"network\.0\.weight \[8, 128\] in the file vs \[16, 128\]",
    ),
    (
        "other_images",
        ValueError,
        r"other_images\.pt.*does not take the images of task .*\[2, 1, 8, 16\]",
    ),
    ("unbounded", ValueError, r"unbounded\.pt.*not bounded to the action range \[-1, 1\].*Linear"),
]


def _check_error(err: BaseException, kind: str) -> None:
    text = str(err)
    assert "weights_only=False" not in text  # never advise loading code from a file
    if kind != "missing":
        assert err.__cause__ is None or "weights_only" not in str(err.__cause__)


@pytest.mark.parametrize(("kind", "error", "message"), CHECKPOINT_CASES)
def test_evaluate_controller_checkpoints(bad_files, tmp_path, kind, error, message):
    """`evaluate task=lane controllers=[xx:FILE]` (loads no models besides the controller)."""
    cfg = compose(
        ["task=lane", "preset=smoke", f"home={tmp_path}", f"controllers=[xx:{bad_files[kind]}]"]
    )
    from spvt_rl.evaluate import run

    with pytest.raises(error, match=message) as info:
        run(cfg, tmp_path / "out")
    _check_error(info.value, kind)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def _carla(ref, tmp_path, *extra):
    return compose(
        ["task=carla_ref", f"task.reference_dir={ref}", "preset=smoke", f"home={tmp_path}",
         "verify.progress=false", "verify.threads=1", "verify.n=4", "verify.k_max=2", *extra]
    )  # fmt: skip


@pytest.mark.reference
@pytest.mark.parametrize(("kind", "error", "message"), CHECKPOINT_CASES)
def test_verify_controller_checkpoints(
    carla_reference_dir, bad_files, tmp_path, kind, error, message
):
    """`verify 'verify.controllers=[xx:FILE]'` on the authors' CARLA task."""
    from spvt_rl.verify.command import run

    cfg = _carla(carla_reference_dir, tmp_path, f"verify.controllers=[xx:{bad_files[kind]}]")
    with pytest.raises(error, match=message) as info:
        run(cfg, tmp_path / "out")
    _check_error(info.value, kind)
    assert not (tmp_path / "out" / "spv_steps.csv").exists()


@pytest.mark.reference
@pytest.mark.parametrize(
    ("kind", "error", "message"),
    [
        ("missing", FileNotFoundError, r"verify\.generator: file not found: .*missing\.pt"),
        ("text", ValueError, r"bad\.pt is not a readable checkpoint: expected a file "),
        ("mismatch", ValueError, r"mismatch\.pt does not match the expected architecture"),
    ],
)
def test_verify_generator_checkpoints(
    carla_reference_dir, bad_files, tmp_path, kind, error, message
):
    from spvt_rl.verify.command import run

    cfg = _carla(carla_reference_dir, tmp_path, f"verify.generator={bad_files[kind]}")
    with pytest.raises(error, match=message):
        run(cfg, tmp_path / "out")


@pytest.mark.reference
def test_verify_generator_of_other_images(carla_reference_dir, tmp_path):
    """A generator that draws 4x4 images for a task of 8x16 images (and a latent of the task's
    size, so the latent check passes): named, with both shapes."""
    from spvt_rl.verify.command import run

    path = tmp_path / "gen44.pt"
    arch = {"kind": "mlp_generator", "latent_dim": 10, "condition_dim": 2,
            "image_shape": [1, 4, 4], "hidden": [8]}  # fmt: skip
    save_checkpoint(path, MLPGenerator(10, 2, (1, 4, 4), hidden=(8,)), arch)
    with pytest.raises(
        ValueError,
        match=r"gen44\.pt.*should give images \[2, 1, 8, 16\]; got images \[2, 1, 4, 4\]",
    ):
        run(_carla(carla_reference_dir, tmp_path, f"verify.generator={path}"), tmp_path / "out")


@pytest.mark.reference
@pytest.mark.parametrize(
    ("kind", "error", "message"),
    [
        ("missing", FileNotFoundError, r"train\.init controller checkpoint not found: .*missing"),
        ("text", ValueError, r"bad\.pt is not a readable train\.init controller checkpoint"),
        (
            "generator_weights",
            ValueError,
            r"generator_weights\.pt does not match the expected architecture MLPController \(the anchor's\): "
            r"missing .*Expected network\.0\.weight",
        ),
    ],
)
def test_train_init_checkpoints(carla_reference_dir, bad_files, tmp_path, kind, error, message):
    """`train train.init=FILE` fails before the first epoch."""
    from spvt_rl.train import run

    cfg = _carla(
        carla_reference_dir, tmp_path, f"train.init={bad_files[kind]}", "train.progress=false"
    )
    with pytest.raises(error, match=message):
        run(cfg, tmp_path / "out")


# ---- initial states ------------------------------------------------------------------------------
def _states_file(tmp_path: Path, name: str, value) -> Path:
    path = tmp_path / name
    torch.save(value, path)
    return path


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (
            torch.tensor([[0.1, 0.0, 1, 0, 0, 0], [float("nan"), 0.0, 1, 0, 0, 0]]),
            r"finite.*rows \[1\]",
        ),
        (
            torch.tensor([[0.1, 0.0, 1, 0, 0, 0], [50.0, 0.0, 1, 0, 0, 0]]),
            r"1 of 2 states lie outside.*row 1 is \[50\.0",
        ),
        (torch.tensor([[0.1, 0.0]]), r"must hold a tensor \[N, 6\].*got \[1, 2\]"),
        ({"states": torch.zeros(2, 6)}, r"must hold a tensor \[N, 6\].*got dict"),
    ],
)
def test_initial_states_file_errors(tmp_path, value, message):
    task = make_task({"name": "lane"})
    path = _states_file(tmp_path, "states.pt", value)
    with pytest.raises(ValueError, match=message):
        load_initial_states(path, task)


def test_initial_states_inside_the_range_load(tmp_path):
    task = make_task({"name": "lane"})
    lo, hi = task.initial_state_bounds()
    states = torch.stack([lo, hi, (lo + hi) / 2])
    assert torch.equal(load_initial_states(_states_file(tmp_path, "s.pt", states), task), states)


@pytest.mark.reference
@pytest.mark.parametrize(
    ("value", "message"),
    [
        (torch.tensor([[10.0, float("nan")]]), "finite"),
        (
            torch.tensor([[10.0, 1.0], [1.0e4, 3.0]]),
            r"outside the initial distribution of task 'carla_ref' \(d in \[-60",
        ),
        (None, r"not a readable verify\.initial_states file"),
        ("missing", r"verify\.initial_states file .*not found"),
    ],
)
def test_verify_initial_states(carla_reference_dir, tmp_path, value, message):
    from spvt_rl.verify.command import run

    if value is None:
        path = tmp_path / "states.pt"
        path.write_text("d,psi\n1,2\n")
    elif isinstance(value, str):
        path = tmp_path / "nowhere.pt"
    else:
        path = _states_file(tmp_path, "states.pt", value)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        run(
            _carla(carla_reference_dir, tmp_path, f"verify.initial_states={path}"), tmp_path / "out"
        )
    assert not (tmp_path / "out" / "spv_steps.csv").exists()


# ---- own-data folder with images of the wrong size -------------------------------------------------
@pytest.fixture
def wrong_size_folder(tmp_path) -> Path:
    """Three 16x32 PNGs for the taxi task (8x16 images) with valid states."""
    folder = tmp_path / "sim"
    folder.mkdir()
    with (folder / "states.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["filename", "d", "psi"])
        for i in range(3):
            Image.fromarray(np.zeros((16, 32), dtype=np.uint8), mode="L").save(folder / f"{i}.png")
            writer.writerow([f"{i}.png", 0.1 * i, 0.0])
    return folder


@pytest.mark.parametrize(
    "command", ["collect", "fit_generator", "pretrain", "invert", "train", "pipeline"]
)
def test_folder_images_of_the_wrong_size(command, wrong_size_folder, tmp_path):
    """Every command that needs the dataset stops at the first image, naming it and both sizes."""
    cfg = compose(
        ["task=taxi", "preset=smoke", f"home={tmp_path / 'home'}", "data.source=folder",
         f"data.path={wrong_size_folder}", "train.progress=false"]
    )  # fmt: skip
    with pytest.raises(DatasetError, match=r"0\.png: image is 16x32, expected 8x16"):
        _run_function(command)(cfg, tmp_path / "out")


@pytest.mark.reference
def test_train_resume_from_a_file_that_is_not_a_checkpoint(
    carla_reference_dir, bad_files, tmp_path
):
    from spvt_rl.train import run

    cfg = _carla(carla_reference_dir, tmp_path, f"train.resume={bad_files['text']}")
    with pytest.raises(ValueError, match=r"bad\.pt is not a readable train\.resume checkpoint"):
        run(cfg, tmp_path / "out")
