"""Tables: CSV files of per-epoch and per-episode rows, and Markdown tables for the reports."""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


def write_history_csv(path: Path, history: Sequence[Mapping[str, Any]]) -> None:
    """Per-epoch losses, columns from the first row (a bare `epoch` header when empty)."""
    if not history:
        path.write_text("epoch\n")
        return
    keys = list(history[0])
    _write_dicts(path, keys, ({k: row.get(k) for k in keys} for row in history))


def write_rows_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Rows with the first row's columns (an empty file when there are none)."""
    if not rows:
        path.write_text("")
        return
    _write_dicts(path, list(rows[0]), rows)


def _write_dicts(path: Path, keys: list[str], rows: Iterable[Mapping[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    """A Markdown table's lines: the header, its rule, then one line per row (cells as text)."""

    def line(cells: Sequence[Any]) -> str:
        return "| " + " | ".join(str(c) for c in cells) + " |"

    return [line(header), line(["---"] * len(header)), *(line(r) for r in rows)]
