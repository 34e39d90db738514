"""Process-wide helpers: seeding, devices, dtype names, torch's thread count."""

from __future__ import annotations

import contextlib
import hashlib
import random
from collections.abc import Iterator

import numpy as np
import torch


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, NumPy and torch; return a CPU `torch.Generator` seeded the same way."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 (libraries that use the global state)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def derived_seed(seed: int, tag: str) -> int:
    """A seed for the stream `tag`, independent of other tags' streams for the same seed."""
    return int(hashlib.sha256(f"{tag}:{int(seed)}".encode()).hexdigest()[:15], 16)


def make_generator(seed: int, device: str | torch.device = "cpu") -> torch.Generator:
    """A fresh `torch.Generator` on `device` seeded with `seed`."""
    return torch.Generator(device=device).manual_seed(int(seed))


def resolve_device(name: str) -> torch.device:
    """`auto` picks CUDA when available; anything else must name a usable device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} was requested but CUDA is not available here")
    return device


def synchronize(device: torch.device) -> None:
    """Wait for the work queued on `device` (a no-op on the CPU), so that a timing taken
    next is the work's and not its launch's."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def resolve_dtype(name: str) -> torch.dtype:
    """Map a config string to a torch floating dtype."""
    try:
        return _DTYPES[name]
    except KeyError:
        raise ValueError(f"unknown dtype {name!r}; choose one of {sorted(_DTYPES)}") from None


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run a block with `torch.set_num_threads(n)` (no change for None); restores afterwards.

    On a small, shared CPU one thread is often faster than two for these small networks.
    """
    previous = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)
