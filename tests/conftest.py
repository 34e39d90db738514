"""Shared fixtures. The authors' CARLA models are read from ../shared (never copied here)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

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
def spvt_home(tmp_path, monkeypatch) -> Path:
    """A private stage cache for one test."""
    home = tmp_path / "spvt-home"
    monkeypatch.setenv("SPVT_HOME", str(home))
    return home
