"""SPV result files: spv_steps.csv, spv_curve.csv, spv_curve.png, summary.md, spv_summary.json.

* `spv_steps.csv`: one column per controller (header = its name), one row per initial state, the
  number of verified steps capped at K (-1: the initial state is unsafe), like the authors'
  published results;
* `spv_curve.csv`: `controller,k,verified_fraction,hoeffding_lb,clopper_pearson_lb,
  falsified_fraction,dynamics_only_fraction,dynamics_only_hoeffding_lb` (the dynamics-only
  columns are the same for every controller: `spvt_rl.verify.vacuity`; NaN when not computed);
* `spv_curve.png`: the Hoeffding lower bound (Theorem 2) against K per controller, the
  falsification upper bound 1 - falsified dotted, the dynamics-only lower bound dashed black;
* `summary.md`: settings, timings, the table at K = 5, 10, 15, 20, 30, 50, 100 (those <= K) and K and whether
  each certificate rises above the dynamics-only line (with CROWN vs sampled action widths);
* `spv_summary.json`: the same verdicts and widths, machine-readable (`spv_summary`).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spvt_rl import atomic
from spvt_rl.verify import stats
from spvt_rl.verify.vacuity import VACUOUS_TOLERANCE, ActionWidths, Vacuity, vacuity

CURVE_COLUMNS = (
    "controller", "k", "verified_fraction", "hoeffding_lb", "clopper_pearson_lb",
    "falsified_fraction", "dynamics_only_fraction", "dynamics_only_hoeffding_lb",
)  # fmt: skip
TABLE_KS = (5, 10, 15, 20, 30, 50, 100)


def table_ks(k_max: int) -> list[int]:
    """The horizons a table shows: the usual ones up to `k_max`, and `k_max` itself."""
    return sorted({*(k for k in TABLE_KS if k <= k_max), int(k_max)})


SUMMARY_JSON = "spv_summary.json"
VACUITY_RULE = (
    f"Rule: a certificate is vacuous when verified - dynamics-only <= {VACUOUS_TOLERANCE:g} "
    "at every K = 0..K_max (fractions of the N states); otherwise its distance to the line is "
    "the max over K of verified - dynamics-only."
)


@dataclass
class ControllerSPV:
    """One controller's per-state results: verified-step counts, first falsified steps, the
    run's dynamics-only step counts (the same states under any action) and action widths."""

    verified_steps: np.ndarray
    first_unsafe: np.ndarray | None = None  # -1 where not falsified; None: not searched
    seconds: dict[str, float] = field(default_factory=dict)
    dynamics_only_steps: np.ndarray | None = None  # None: not computed
    widths: ActionWidths | None = None
    #: boxes (or pieces) the reach's bound passes bounded: a count of its work, whatever the
    #: machine's load (None: not counted)
    boxes_bounded: int | None = None

    def curve(self, k_max: int, delta: float) -> dict[str, np.ndarray]:
        table = stats.spv_table(self.verified_steps, k_max, delta)
        ks = table["k"]
        if self.first_unsafe is None:
            falsified = np.full(ks.shape, np.nan)
        else:
            fu = np.asarray(self.first_unsafe)
            falsified = ((fu[None, :] >= 0) & (fu[None, :] <= ks[:, None])).mean(axis=1)
        table["falsified_fraction"] = falsified
        if self.dynamics_only_steps is None:
            table["dynamics_only_fraction"] = np.full(ks.shape, np.nan)
            table["dynamics_only_hoeffding_lb"] = np.full(ks.shape, np.nan)
        else:
            dyn = stats.spv_table(self.dynamics_only_steps, k_max, delta)
            table["dynamics_only_fraction"] = dyn["verified_fraction"]
            table["dynamics_only_hoeffding_lb"] = dyn["hoeffding_lb"]
        return table

    def vacuity(self, k_max: int) -> Vacuity | None:
        """The vacuity verdict against the dynamics-only curve (None when it was not computed)."""
        if self.dynamics_only_steps is None:
            return None
        return vacuity(
            stats.verified_fraction(self.verified_steps, k_max),
            stats.verified_fraction(self.dynamics_only_steps, k_max),
        )


def write_steps_csv(path: Path, results: Mapping[str, ControllerSPV]) -> None:
    names = list(results)
    columns = [np.asarray(results[n].verified_steps) for n in names]
    with atomic.atomic_open(path, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        writer.writerows(zip(*(c.tolist() for c in columns)))


def write_curve_csv(
    path: Path, results: Mapping[str, ControllerSPV], k_max: int, delta: float
) -> dict[str, dict[str, np.ndarray]]:
    curves = {name: r.curve(k_max, delta) for name, r in results.items()}
    with atomic.atomic_open(path, newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CURVE_COLUMNS)
        for name, c in curves.items():
            for i, k in enumerate(c["k"]):
                writer.writerow(
                    [name, int(k)] + [f"{float(c[col][i]):.6f}" for col in CURVE_COLUMNS[2:]]
                )
    return curves


def plot_curves(path: Path, curves: Mapping[str, Mapping[str, np.ndarray]], title: str) -> None:
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    fig = Figure(figsize=(5.5, 3.8), dpi=120)
    ax = fig.subplots()
    for i, (name, c) in enumerate(curves.items()):
        color = f"C{i}"
        ax.plot(c["k"], c["hoeffding_lb"], color=color, lw=2, label=f"{name} (lower bound)")
        if np.isfinite(c["falsified_fraction"]).all():
            ax.plot(
                c["k"], 1.0 - c["falsified_fraction"], color=color, ls=":", lw=1,
                label=f"{name} (1 - falsified)",
            )  # fmt: skip
    dyn = dynamics_only_curve(curves)
    if dyn is not None:
        ax.plot(
            dyn["k"], dyn["dynamics_only_hoeffding_lb"], color="black", ls="--", lw=1.2,
            label="dynamics only: any action (lower bound)",
        )  # fmt: skip
    ax.set_xlabel("horizon K (steps)")
    ax.set_ylabel("P(safe for K steps)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlim(0, max(int(c["k"][-1]) for c in curves.values()) or 1)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:  # keeps the .png suffix
        fig.savefig(tmp)


def dynamics_only_curve(
    curves: Mapping[str, Mapping[str, np.ndarray]],
) -> Mapping[str, np.ndarray] | None:
    """The run's dynamics-only curve (every controller carries the same one), or None."""
    for c in curves.values():
        if np.isfinite(c["dynamics_only_fraction"]).all():
            return c
    return None


def _fmt(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.3f}"


def write_summary(
    path: Path,
    curves: Mapping[str, Mapping[str, np.ndarray]],
    results: Mapping[str, ControllerSPV],
    settings: Mapping[str, Any],
    k_max: int,
    delta: float = 0.05,
    verdicts: Mapping[str, Any] | None = None,
) -> None:
    """summary.md; `verdicts` (`spv_summary`) adds the dynamics-only section."""
    ks = table_ks(k_max)
    lines = ["# Semi-probabilistic verification", "", "## Settings", ""]
    lines += [f"- {key}: {value}" for key, value in settings.items()]
    lines += ["", "## Timings (seconds: wall clock, and CPU time of this process)", ""]
    for name, r in results.items():
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r.seconds.items())
        if r.boxes_bounded is not None:
            parts += f"; boxes bounded by the reach: {r.boxes_bounded}"
        lines.append(f"- {name}: {parts}")
    lines += [
        "",
        "## Results",
        "",
        "verified = fraction of the N initial states verified safe for K steps; "
        "Hoeffding = Theorem 2's lower bound on P(safe for K steps), Clopper-Pearson = exact "
        "one-sided binomial bound (both with confidence 1 - delta); falsified = fraction shown "
        "unsafe by a concrete trajectory (so P <= 1 - falsified on these states); "
        "dynamics-only = fraction verified when every step may take any action (what any "
        "controller gets, see below).",
        "",
        "| controller | K | verified | dynamics-only | Hoeffding LB | Clopper-Pearson LB | "
        "falsified |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in curves.items():
        for k in ks:
            lines.append(
                f"| {name} | {k} | {_fmt(c['verified_fraction'][k])} | "
                f"{_fmt(c['dynamics_only_fraction'][k])} | "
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
    if verdicts is not None:
        lines += ["", *informativeness_lines(verdicts)]
    atomic.write_text(path, "\n".join(lines) + "\n")


def spv_summary(results: Mapping[str, ControllerSPV], k_max: int, delta: float) -> dict[str, Any]:
    """Machine-readable verdicts: the dynamics-only curve and, per controller, the vacuity
    verdict (`spvt_rl.verify.vacuity`) and the CROWN / sampled action widths."""
    first = next(iter(results.values()))
    dyn = None
    if first.dynamics_only_steps is not None:
        table = first.curve(k_max, delta)
        dyn = {
            "verified_fraction": table["dynamics_only_fraction"].tolist(),
            "hoeffding_lb": table["dynamics_only_hoeffding_lb"].tolist(),
        }
    controllers: dict[str, Any] = {}
    for name, r in results.items():
        verdict = r.vacuity(k_max)
        entry: dict[str, Any] = {} if verdict is None else verdict.as_dict()
        if verdict is not None:
            entry["verdict"] = verdict.describe()
        if r.widths is not None:
            entry["action_width"] = r.widths.summary()
        if r.boxes_bounded is not None:
            entry["boxes_bounded"] = int(r.boxes_bounded)
        controllers[name] = entry
    return {
        "n": len(first.verified_steps),
        "k_max": int(k_max),
        "delta": float(delta),
        "vacuity_rule": VACUITY_RULE,
        "dynamics_only": dyn,
        "controllers": controllers,
    }


def vacuity_fields(r: ControllerSPV, k_max: int, delta: float) -> dict[str, Any]:
    """Flat JSON fields for one controller (train's results.json): dynamics-only fraction and
    Hoeffding bound at K = 5, 10, 15, 20, 30, 50, 100 (up to k_max) and k_max, the vacuity verdict, the widths."""
    out: dict[str, Any] = {}
    verdict = r.vacuity(k_max)
    if verdict is not None:
        table = r.curve(k_max, delta)
        for k in table_ks(k_max):
            out[f"dynamics_only_K{k}"] = float(table["dynamics_only_fraction"][k])
            out[f"dynamics_only_hoeffding_lb_K{k}"] = float(table["dynamics_only_hoeffding_lb"][k])
        out.update(verdict.as_dict())
    if r.widths is not None:
        out.update({k: v for k, v in r.widths.summary().items() if k != "aggregation"})
    return out


def informativeness_lines(verdicts: Mapping[str, Any], level: int = 2) -> list[str]:
    """Markdown for `spv_summary`: the dynamics-only line, each controller's verdict and its
    action widths (summary.md and, one heading `level` down, the pipeline report)."""
    lines = [f"{'#' * level} Does the certificate depend on the controller?", ""]
    dyn = verdicts.get("dynamics_only")
    if dyn is None:
        return [*lines, "_The dynamics-only curve was not computed in this run._", ""]
    k_max = int(verdicts["k_max"])
    ks = table_ks(k_max)
    frac = ", ".join(f"K={k}: {dyn['verified_fraction'][k]:.3f}" for k in ks)
    lines += [
        "Dynamics-only line: the fraction of the same initial states verified when every step "
        "may take any action in the full range (the task's interval step with the action box "
        "[-1, 1], no network), i.e. what any controller gets. " + VACUITY_RULE,
        "",
        f"- dynamics-only verified fraction: {frac}",
    ]
    for name, entry in verdicts["controllers"].items():
        if "verdict" in entry:
            lines.append(f"- **{name}**: {entry['verdict']}")
    rows = [
        (n, e["action_width"]) for n, e in verdicts["controllers"].items() if "action_width" in e
    ]
    if rows:
        samples = rows[0][1]["latent_samples"]
        lines += [
            "",
            "Action width at the initial point states (controller output, max over action "
            "dimensions; the full range is 2): the bound method's width over the latent box "
            f"(and image eps) against max - min over {samples} sampled latents per state (box "
            "corners and uniform draws; a lower estimate of the true range). Median and 90th "
            "percentile over the states.",
            "",
            "| controller | bound width median | bound width p90 | sampled width median | "
            "sampled width p90 |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, w in rows:
            lines.append(
                f"| {name} | {_fmt(w['crown_width_median'])} | {_fmt(w['crown_width_p90'])} | "
                f"{_fmt(w['sampled_width_median'])} | {_fmt(w['sampled_width_p90'])} |"
            )
    return [*lines, ""]


def read_spv_summary(path: str | Path) -> dict[str, Any] | None:
    """spv_summary.json, or None when the run did not write one."""
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else None


def write_spv_report(
    out_dir: str | Path,
    results: Mapping[str, ControllerSPV],
    k_max: int,
    delta: float,
    settings: Mapping[str, Any],
    title: str = "SPV lower bound",
) -> dict[str, Path]:
    """Write the five result files into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "steps": out / "spv_steps.csv",
        "curve": out / "spv_curve.csv",
        "plot": out / "spv_curve.png",
        "summary": out / "summary.md",
        "verdicts": out / SUMMARY_JSON,
    }
    write_steps_csv(paths["steps"], results)
    curves = write_curve_csv(paths["curve"], results, k_max, delta)
    plot_curves(paths["plot"], curves, title)
    verdicts = spv_summary(results, k_max, delta)
    atomic.write_text(paths["verdicts"], json.dumps(verdicts, indent=1))
    write_summary(paths["summary"], curves, results, settings, k_max, delta, verdicts)
    return paths


def read_curve_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of spv_curve.csv with numbers parsed (for tests and tools)."""
    with Path(path).open() as fh:
        rows = list(csv.DictReader(fh))
    out: list[dict[str, Any]] = []
    for row in rows:
        parsed: dict[str, Any] = {"controller": row["controller"], "k": int(row["k"])}
        for col in CURVE_COLUMNS[2:]:
            parsed[col] = float(row.get(col) or "nan")  # older files lack the newer columns
        out.append(parsed)
    return out


def curve_rows(rows: Sequence[Mapping[str, Any]], controller: str) -> list[Mapping[str, Any]]:
    return [r for r in rows if r["controller"] == controller]
