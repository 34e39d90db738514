"""Atomic file writes: a killed write never leaves a file that looks complete.

Every writer goes to a temporary sibling (same folder, so the rename stays on one file system)
and `os.replace` moves it over the target only once it is fully written and closed. A crash or
kill before that leaves the old file (or none) plus at most a `.NAME.tmp-PID.SUFFIX` leftover,
which no reader mistakes for the real file; an exception removes the temporary file. The
temporary name keeps the target's suffix, so writers that pick a format from it (matplotlib's
`savefig`) still work.

One helper for the whole project (checkpoints, trainer state, CSV/JSON/markdown reports,
figures); directory-sized artifacts use the same idea in `spvt_rl.stages`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


def temporary_sibling(path: str | os.PathLike) -> Path:
    """The temporary name `atomic_path` writes to for `path`."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; on a clean exit it replaces `path` (parents are made)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """`open(path, mode)` for writing, made atomic (e.g. `atomic_open(p, newline="")` for csv)."""
    if not mode.startswith(("w", "x")):
        raise ValueError(f"atomic_open writes a whole file: mode must be 'w' or 'x', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh


def write_text(path: str | os.PathLike, text: str) -> Path:
    """`Path.write_text`, atomic."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def torch_save(payload: Mapping[str, Any] | Any, path: str | os.PathLike) -> Path:
    """`torch.save(payload, path)`, atomic."""
    import torch  # here, so that text writers need no torch import

    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


__all__ = ["atomic_open", "atomic_path", "temporary_sibling", "torch_save", "write_text"]
