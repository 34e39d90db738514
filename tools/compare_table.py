"""Print a `python -m spvt_rl.compare` run's table at other horizons, from the run's own files.

    python tools/compare_table.py <compare run folder> --ks 10 30 50 70

Reads `verify*/spv_curve.csv` (verify runs to K = max(compare.table_ks, verify.k_max), so a
run holds longer horizons than its table shows) and `evaluate/eval_summary.json`; prints the
markdown table `compare.md` would hold with these horizons. Nothing is re-run.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from spvt_rl.reports.compare import COMPARE_CSV, comparison_rows, comparison_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a compare run folder (holds compare.csv)")
    parser.add_argument("--ks", type=int, nargs="+", required=True, help="horizons K")
    args = parser.parse_args()
    with (args.run / COMPARE_CSV).open() as fh:
        listed = list(csv.DictReader(fh))
    methods = [row["method"] for row in listed]
    own = [row["method"] for row in listed if row.get("generator") == "own"]
    failures = {row["method"]: row["failed"] for row in listed if row.get("failed")}
    curves = {name: args.run / "verify" / "spv_curve.csv" for name in methods}
    curves.update({name: args.run / f"verify_{name}" / "spv_curve.csv" for name in own})
    rows = comparison_rows(
        methods, curves, args.run / "evaluate" / "eval_summary.json", args.ks, failures, own
    )
    print("\n".join(comparison_table([rows], args.ks)))


if __name__ == "__main__":
    main()
