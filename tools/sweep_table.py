"""Collect a `python -m spvt_rl.train -m ...` sweep into one table.

    python tools/sweep_table.py multirun/train/2026-01-01_12-00-00 [--k 10]

Every job folder below DIR that holds a `results.json` (written by `spvt_rl.train`) becomes a
row: the job's command-line overrides (from Hydra's `.hydra/overrides.yaml`), the Hoeffding
lower bound at K for the anchor and the trained controller, the trained controller's episode
reward and imitation MSE, and the training time. Prints a Markdown table and writes
`sweep_table.md` and `sweep_table.csv` into DIR.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import yaml


def job_overrides(job: Path) -> dict[str, str]:
    """`key=value` overrides Hydra recorded for the job (empty when it was not a Hydra job)."""
    path = job / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    out: dict[str, str] = {}
    for item in yaml.safe_load(path.read_text()) or []:
        key, _, value = str(item).partition("=")
        out[key.lstrip("+~")] = value
    return out


def collect(root: Path, k: int) -> tuple[list[str], list[dict[str, Any]]]:
    """(override columns, rows) for every job below `root`."""
    rows: list[dict[str, Any]] = []
    keys: list[str] = []
    for result in sorted(root.rglob("results.json")):
        job = result.parent
        data = json.loads(result.read_text())
        overrides = job_overrides(job)
        for key in overrides:
            if key not in keys:
                keys.append(key)
        ctrl = data.get("controllers", {})
        anchor, spvt = ctrl.get("anchor", {}), ctrl.get("spvt", {})
        rows.append(
            {
                "job": str(job.relative_to(root)),
                **overrides,
                f"anchor LB K={k}": anchor.get(f"hoeffding_lb_K{k}"),
                f"spvt LB K={k}": spvt.get(f"hoeffding_lb_K{k}"),
                "spvt reward": spvt.get("mean_episode_reward"),
                "anchor reward": anchor.get("mean_episode_reward"),
                "spvt imitation MSE": spvt.get("imitation_mse"),
                "train s": data.get("train_seconds"),
            }
        )
    # columns that vary across the sweep first
    varying = [key for key in keys if len({r.get(key) for r in rows}) > 1]
    fixed = [key for key in keys if key not in varying]
    return varying + fixed, rows


def _fmt(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_tables(root: Path, keys: list[str], rows: list[dict[str, Any]]) -> str:
    if not rows:
        raise SystemExit(f"no results.json below {root}: is it a spvt_rl.train (multi)run folder?")
    metric_cols = [c for c in rows[0] if c not in keys and c != "job"]
    cols = ["job", *keys, *metric_cols]
    with (root / "sweep_table.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=cols)
        writer.writeheader()
        for row in rows:
            writer.writerow({c: row.get(c) for c in cols})
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(c)) for c in cols) + " |")
    table = "\n".join(lines) + "\n"
    (root / "sweep_table.md").write_text(table)
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="multirun folder of a spvt_rl.train sweep")
    parser.add_argument("--k", type=int, default=10, help="horizon of the lower-bound column")
    args = parser.parse_args(argv)
    if not args.dir.is_dir():
        parser.error(f"{args.dir} is not a folder")
    keys, rows = collect(args.dir, args.k)
    sys.stdout.write(write_tables(args.dir, keys, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
