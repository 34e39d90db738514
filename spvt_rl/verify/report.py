"""SPV result files: spv_steps.csv, spv_curve.csv, spv_curve.png, summary.md.

* `spv_steps.csv`: one column per controller (header = its name), one row per initial state, the
  number of verified steps capped at K (-1: the initial state is unsafe), like the authors'
  published results;
* `spv_curve.csv`: `controller,k,verified_fraction,hoeffding_lb,clopper_pearson_lb,falsified_fraction`;
* `spv_curve.png`: the Hoeffding lower bound (Theorem 2) against K per controller, with the
  falsification upper bound 1 - falsified as a dashed line;
* `summary.md`: settings, timings and the table at K = 5, 10, 15, 20, 50 (those <= K).
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spvt_rl.verify import stats

CURVE_COLUMNS = (
    "controller", "k", "verified_fraction", "hoeffding_lb", "clopper_pearson_lb",
    "falsified_fraction",
)  # fmt: skip
TABLE_KS = (5, 10, 15, 20, 50)


@dataclass
class ControllerSPV:
    """One controller's per-state results: verified-step counts and first falsified steps."""

    verified_steps: np.ndarray
    first_unsafe: np.ndarray | None = None  # -1 where not falsified; None: not searched
    seconds: dict[str, float] = field(default_factory=dict)

    def curve(self, k_max: int, delta: float) -> dict[str, np.ndarray]:
        table = stats.spv_table(self.verified_steps, k_max, delta)
        ks = table["k"]
        if self.first_unsafe is None:
            falsified = np.full(ks.shape, np.nan)
        else:
            fu = np.asarray(self.first_unsafe)
            falsified = ((fu[None, :] >= 0) & (fu[None, :] <= ks[:, None])).mean(axis=1)
        table["falsified_fraction"] = falsified
        return table


def write_steps_csv(path: Path, results: Mapping[str, ControllerSPV]) -> None:
    names = list(results)
    columns = [np.asarray(results[n].verified_steps) for n in names]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        writer.writerows(zip(*(c.tolist() for c in columns)))


def write_curve_csv(
    path: Path, results: Mapping[str, ControllerSPV], k_max: int, delta: float
) -> dict[str, dict[str, np.ndarray]]:
    curves = {name: r.curve(k_max, delta) for name, r in results.items()}
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CURVE_COLUMNS)
        for name, c in curves.items():
            for i, k in enumerate(c["k"]):
                writer.writerow(
                    [name, int(k)] + [f"{float(c[col][i]):.6f}" for col in CURVE_COLUMNS[2:]]
                )
    return curves


def plot_curves(path: Path, curves: Mapping[str, Mapping[str, np.ndarray]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
    for i, (name, c) in enumerate(curves.items()):
        color = f"C{i}"
        ax.plot(c["k"], c["hoeffding_lb"], color=color, lw=2, label=f"{name} (lower bound)")
        if np.isfinite(c["falsified_fraction"]).all():
            ax.plot(
                c["k"], 1.0 - c["falsified_fraction"], color=color, ls="--", lw=1,
                label=f"{name} (1 - falsified)",
            )  # fmt: skip
    ax.set_xlabel("horizon K (steps)")
    ax.set_ylabel("P(safe for K steps)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlim(0, max(int(c["k"][-1]) for c in curves.values()) or 1)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.3f}"


def write_summary(
    path: Path,
    curves: Mapping[str, Mapping[str, np.ndarray]],
    results: Mapping[str, ControllerSPV],
    settings: Mapping[str, Any],
    k_max: int,
    delta: float = 0.05,
) -> None:
    ks = [k for k in TABLE_KS if k <= k_max] or [k_max]
    lines = ["# Semi-probabilistic verification", "", "## Settings", ""]
    lines += [f"- {key}: {value}" for key, value in settings.items()]
    lines += ["", "## Timings (seconds: wall clock, and CPU time of this process)", ""]
    for name, r in results.items():
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r.seconds.items())
        lines.append(f"- {name}: {parts}")
    lines += [
        "",
        "## Results",
        "",
        "verified = fraction of the N initial states verified safe for K steps; "
        "Hoeffding = Theorem 2's lower bound on P(safe for K steps), Clopper-Pearson = exact "
        "one-sided binomial bound (both with confidence 1 - delta); falsified = fraction shown "
        "unsafe by a concrete trajectory (so P <= 1 - falsified on these states).",
        "",
        "| controller | K | verified | Hoeffding LB | Clopper-Pearson LB | falsified |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in curves.items():
        for k in ks:
            lines.append(
                f"| {name} | {k} | {_fmt(c['verified_fraction'][k])} | "
                f"{_fmt(c['hoeffding_lb'][k])} | {_fmt(c['clopper_pearson_lb'][k])} | "
                f"{_fmt(c['falsified_fraction'][k])} |"
            )
    n = len(next(iter(results.values())).verified_steps)
    if delta <= 0.5:
        lines += [
            "",
            f"For all K at once (one-sided DKW-Massart): P(safe for K steps) >= verified - "
            f"{stats.dkw_radius(n, delta):.4f} for every K simultaneously, with confidence "
            f"1 - {delta}. spv_steps.csv holds each state's verified-step count (-1: the "
            "initial state itself is unsafe).",
        ]
    path.write_text("\n".join(lines) + "\n")


def write_spv_report(
    out_dir: str | Path,
    results: Mapping[str, ControllerSPV],
    k_max: int,
    delta: float,
    settings: Mapping[str, Any],
    title: str = "SPV lower bound",
) -> dict[str, Path]:
    """Write the four result files into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "steps": out / "spv_steps.csv",
        "curve": out / "spv_curve.csv",
        "plot": out / "spv_curve.png",
        "summary": out / "summary.md",
    }
    write_steps_csv(paths["steps"], results)
    curves = write_curve_csv(paths["curve"], results, k_max, delta)
    plot_curves(paths["plot"], curves, title)
    write_summary(paths["summary"], curves, results, settings, k_max, delta)
    return paths


def read_curve_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of spv_curve.csv with numbers parsed (for tests and tools)."""
    with Path(path).open() as fh:
        rows = list(csv.DictReader(fh))
    out: list[dict[str, Any]] = []
    for row in rows:
        parsed: dict[str, Any] = {"controller": row["controller"], "k": int(row["k"])}
        for col in CURVE_COLUMNS[2:]:
            parsed[col] = float(row[col])
        out.append(parsed)
    return out


def curve_rows(rows: Sequence[Mapping[str, Any]], controller: str) -> list[Mapping[str, Any]]:
    return [r for r in rows if r["controller"] == controller]
