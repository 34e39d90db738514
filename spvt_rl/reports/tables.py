"""CSV tables of per-epoch and per-episode rows."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def write_history_csv(path: Path, history: Sequence[Mapping[str, Any]]) -> None:
    """Per-epoch losses, columns from the first row (a bare `epoch` header when empty)."""
    if not history:
        path.write_text("epoch\n")
        return
    keys = list(history[0])
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for row in history:
            writer.writerow({k: row.get(k) for k in keys})


def write_rows_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Rows with the first row's columns (an empty file when there are none)."""
    if not rows:
        path.write_text("")
        return
    keys = list(rows[0])
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
