"""Shared fixtures. The authors' CARLA models are read from ../shared (never copied here)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def reference_dir() -> Path | None:
    """Folder with the authors' released CARLA models, or None when it is not available.

    `SPVT_REFERENCE_DIR` wins; otherwise `../shared/reference/spvt_carla` next to the checkout.
    """
    env = os.environ.get("SPVT_REFERENCE_DIR")
    candidate = Path(env) if env else REPO_ROOT.parent / "shared" / "reference" / "spvt_carla"
    needed = ("mlp_generator.pth", "pid_controller.pth", "carla_states.pt")
    if all((candidate / name).is_file() for name in needed):
        return candidate
    return None


@pytest.fixture(scope="session")
def carla_reference_dir() -> Path:
    """Path to the authors' CARLA models; skips the test cleanly when they are absent."""
    path = reference_dir()
    if path is None:
        pytest.skip("authors' CARLA reference models not found (../shared/reference/spvt_carla)")
    return path


@pytest.fixture
def spvt_log(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    """The INFO messages of spvt_rl's loggers (what a command shows on its console)."""
    caplog.set_level(logging.INFO, logger="spvt_rl")
    return caplog


@pytest.fixture
def new_user(tmp_path, monkeypatch) -> Path:
    """What a new user has: no SPVT_HOME and an empty home folder."""
    home = tmp_path / "user"
    home.mkdir()
    monkeypatch.delenv("SPVT_HOME", raising=False)
    monkeypatch.setenv("HOME", str(home))
    return home


@pytest.fixture
def spvt_home(tmp_path, monkeypatch) -> Path:
    """A private stage cache for one test."""
    home = tmp_path / "spvt-home"
    monkeypatch.setenv("SPVT_HOME", str(home))
    return home


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small networks: one torch thread is as fast on an idle CPU and avoids OpenMP spin-waiting
    (10-40x slowdowns) when other processes share the 2 cores. Use it per module with
    `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    """One stage cache per test module: later tests reuse the artifacts of earlier ones."""
    return tmp_path_factory.mktemp("spvt-home")
