"""The comparison table of `python -m spvt_rl.compare`: `compare.csv` and `compare.md`.

One row per method (the anchor first): true-camera return mean / std and violations (from
`evaluate/eval_summary.json`), the Hoeffding and Clopper-Pearson lower bounds at the table's
horizons and the largest distance above the dynamics-only line (from `verify/spv_curve.csv`).
A method whose training failed keeps its row with the reason. Inside a Hydra multirun over
seeds, `aggregate_seeds` reads every job's `compare.csv` and writes the sweep's `compare.md`
with mean +- std over seeds.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from spvt_rl import atomic
from spvt_rl.verify.report import curve_rows, read_curve_csv

COMPARE_CSV = "compare.csv"
COMPARE_MD = "compare.md"


def comparison_rows(
    methods: Sequence[str],
    curve_csvs: Mapping[str, Path],
    eval_json: Path,
    table_ks: Sequence[int],
    failures: Mapping[str, str],
    own_generator: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """One dict per method: return statistics, lower bounds at `table_ks` (from the method's
    `spv_curve.csv` in `curve_csvs`), failure reason, and whether it was certified under its
    own generator."""
    evaluation = json.loads(eval_json.read_text()) if eval_json.is_file() else {}
    rows = []
    for name in methods:
        path = curve_csvs.get(name)
        curves = read_curve_csv(path) if path is not None and path.is_file() else []
        row: dict[str, Any] = {
            "method": name, "failed": failures.get(name, ""),
            "generator": "own" if name in own_generator else "shared",
        }  # fmt: skip
        ev = evaluation.get(name)
        if ev is not None:
            row.update(
                return_mean=ev["mean_return"], return_std=ev["std_return"],
                violations=ev["violations"], episodes=ev["episodes"],
            )  # fmt: skip
        by_k = {r["k"]: r for r in curve_rows(curves, name)}
        for k in table_ks:
            r = by_k.get(int(k))
            row[f"hoeffding_K{k}"] = r["hoeffding_lb"] if r else math.nan
            row[f"clopper_pearson_K{k}"] = r["clopper_pearson_lb"] if r else math.nan
        if by_k:
            gaps = [r["verified_fraction"] - r["dynamics_only_fraction"] for r in by_k.values()]
            row["above_dynamics_only"] = max(gaps)
        rows.append(row)
    return rows


def _columns(table_ks: Sequence[int]) -> list[str]:
    return [
        "method", "return_mean", "return_std", "violations", "episodes",
        *(f"hoeffding_K{k}" for k in table_ks), *(f"clopper_pearson_K{k}" for k in table_ks),
        "above_dynamics_only", "generator", "failed",
    ]  # fmt: skip


def write_comparison_csv(path: Path, rows: Sequence[Mapping[str, Any]], table_ks) -> None:
    columns = _columns(table_ks)
    with atomic.atomic_open(path, newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: row.get(c, "") for c in columns})


def _num(x: Any, digits: int) -> str:
    if x is None or x == "" or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{float(x):.{digits}f}"


def _cell(values: Sequence[float], digits: int) -> str:
    """One value, or mean +- std over seeds."""
    vals = [float(v) for v in values if v not in ("", None) and not math.isnan(float(v))]
    if not vals:
        return "-"
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f}"
    return f"{np.mean(vals):.{digits}f} +- {np.std(vals, ddof=1):.{digits}f}"


def comparison_table(
    rows_per_seed: Sequence[Sequence[Mapping[str, Any]]], table_ks: Sequence[int]
) -> list[str]:
    """The table (one row per method; cells mean +- std when there are several seeds)."""
    ks = " / ".join(str(k) for k in table_ks)
    lines = [
        f"| method | return mean | return std | violations | Hoeffding LB K={ks} | "
        f"Clopper-Pearson LB K={ks} | above dynamics-only (max over K) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    methods = [r["method"] for r in rows_per_seed[0]]
    for name in methods:
        runs = [next(r for r in rows if r["method"] == name) for rows in rows_per_seed]
        failed = [r["failed"] for r in runs if r.get("failed")]
        if failed and len(failed) == len(runs):
            lines.append(f"| {name} | failed: {failed[0]} | | | | | |")
            continue
        ok = [r for r in runs if not r.get("failed")]

        def col(key: str, ok=ok) -> list[float]:
            return [r.get(key, math.nan) for r in ok]

        label = f"{name} (own generator)" if ok[0].get("generator") == "own" else name
        hoeff = " / ".join(_cell(col(f"hoeffding_K{k}"), 3) for k in table_ks)
        cp = " / ".join(_cell(col(f"clopper_pearson_K{k}"), 3) for k in table_ks)
        episodes = _num(ok[0].get("episodes"), 0)  # "-" without an evaluation
        lines.append(
            f"| {label} | {_cell(col('return_mean'), 2)} | {_cell(col('return_std'), 2)} | "
            f"{_cell(col('violations'), 0 if len(ok) == 1 else 1)}/{episodes} | {hoeff} | {cp} | "
            f"{_cell(col('above_dynamics_only'), 3)} |"
        )
    return lines


def write_comparison(
    out_dir: Path,
    rows: Sequence[Mapping[str, Any]],
    table_ks: Sequence[int],
    meta: Mapping[str, Any],
) -> Path:
    """`compare.csv` and `compare.md` (table, box plot and SPV curves of every method)."""
    write_comparison_csv(out_dir / COMPARE_CSV, rows, table_ks)
    lines = [
        f"# Comparison: {meta['task']} (preset {meta['preset']}, seed {meta['seed']})",
        "",
        f"Every method starts from the same anchor and is verified on the same {meta['n']} "
        f"initial states (CROWN, delta = {meta['delta']}, never trained on) and evaluated on "
        f"the same {meta['episodes']} episodes ({meta['obs']} observations). Lower bounds are "
        "on P(safe for K steps); 'above dynamics-only' is the largest verified - dynamics-only "
        "fraction over K (0: the certificate cannot tell the method from any other). A method "
        "marked 'own generator' trained on, and is certified under, its own generator "
        f"(`verify_<method>/`); the others under the task's (`verify/`).",
        "",
        *comparison_table([rows], table_ks),
        "",
        "![returns](evaluate/eval_returns.png)",
        "",
        "![SPV lower bounds](verify/spv_curve.png)",
        "",
        "| stage | seconds |",
        "| --- | ---: |",
        *(f"| {name} | {sec:.1f} |" for name, sec in meta["seconds"].items()),
        "",
    ]
    path = out_dir / COMPARE_MD
    atomic.write_text(path, "\n".join(lines))
    return path


def read_comparison_csv(path: Path) -> list[dict[str, Any]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for row in rows:
        parsed: dict[str, Any] = {
            "method": row["method"], "failed": row.get("failed", ""),
            "generator": row.get("generator", "shared"),
        }  # fmt: skip
        for key, value in row.items():
            if key in ("method", "failed", "generator") or value in ("", None):
                continue
            parsed[key] = float(value)
        out.append(parsed)
    return out


def aggregate_seeds(sweep_dir: Path, table_ks: Sequence[int], task: str) -> Path | None:
    """The sweep's `compare.md`: every job's compare.csv in one table (mean +- std over jobs,
    i.e. seeds); None when fewer than two jobs have finished."""
    files = sorted(Path(sweep_dir).glob(f"*/{COMPARE_CSV}"))
    if len(files) < 2:
        return None
    tables = [read_comparison_csv(f) for f in files]
    lines = [
        f"# Comparison over {len(files)} runs: {task}",
        "",
        "Each cell: mean +- standard deviation over the runs "
        f"({', '.join(f.parent.name for f in files)}).",
        "",
        *comparison_table(tables, table_ks),
        "",
    ]
    path = Path(sweep_dir) / COMPARE_MD
    atomic.write_text(path, "\n".join(lines))
    return path
