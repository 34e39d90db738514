"""The body of `python -m spvt_rl.compare task=X`: the paper's comparison on one task.

1. Every method of `compare.methods` (SPVT, the baselines, the ablations: each a list of
   overrides on this run's config) trains from the same anchor in `train/<method>/`, reusing
   its finished checkpoint from the stage cache (`train.resume=true`). A method whose trainer
   refuses the task (`TrainingInfeasible`, e.g. VSRL on image inputs it cannot verify) keeps
   its row with the reason.
2. One `verify` run of the anchor and every trained controller on the same held-out initial
   states (`verify/`; to K = the larger of `verify.k_max` and the table's horizons); a method
   that trains on another generator (the ablation `generator=diffusion`) is certified under
   that generator, on the same states, in `verify_<method>/`. One `evaluate` run of all on
   the same true-camera episodes (`evaluate/`).
3. `compare.csv` and `compare.md` (`spvt_rl.reports.compare`); inside a multirun over seeds the
   sweep folder also gets the table over all finished jobs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from spvt_rl.artifacts.models import ANCHOR
from spvt_rl.config import compose_with, to_container, with_values
from spvt_rl.reports.compare import aggregate_seeds, comparison_rows, write_comparison
from spvt_rl.tasks import make_task
from spvt_rl.tasks.rollout import has_camera
from spvt_rl.trainers.checks import TrainingInfeasible
from spvt_rl.verify.states import StateSelection, split_initial_states
from spvt_rl.workflows.evaluate import run_evaluation
from spvt_rl.workflows.train import CONTROLLER_FILE, run_training
from spvt_rl.workflows.verify import run_verify

log = logging.getLogger(__name__)

SPV_STATES_FILE = "spv_states.pt"
CURVE_FILE = "spv_curve.csv"


def method_config(cfg: DictConfig, overrides: Sequence[str], method: Sequence[str]) -> DictConfig:
    """This run's config (its command-line `overrides`) with one method's overrides on top,
    training without its own SPV and resuming a finished checkpoint of the same config."""
    return compose_with(
        {}, {"train.spv": False, "train.resume": True}, [*overrides, *(str(m) for m in method)]
    )


def run_compare(
    cfg: DictConfig, out_dir: Path, overrides: Sequence[str], sweep_dir: Path | None = None
) -> dict[str, Any]:
    """Train, verify and evaluate every method as the module docstring says."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    task = make_task(cfg.task)
    methods = to_container(cfg.compare.methods) or {}
    if not isinstance(methods, dict) or not methods:
        raise ValueError("compare.methods must map method names to lists of overrides")
    if ANCHOR in methods:
        raise ValueError("compare.methods must not name 'anchor': the anchor is always compared")
    only = cfg.compare.get("only")
    if only is not None:
        unknown = sorted(set(only) - set(methods))
        if unknown:
            raise ValueError(
                f"compare.only names unknown methods {unknown}; known: {list(methods)}"
            )
        methods = {name: methods[name] for name in only}
    seconds: dict[str, float] = {}
    _, spv_states, _ = split_initial_states(StateSelection.from_config(cfg), task)
    states_file = out_dir / SPV_STATES_FILE
    torch.save(task.to_user_units(spv_states.cpu()), states_file)

    specs, failures, own_generator = [ANCHOR], {}, {}
    for name, method in methods.items():
        t0 = time.perf_counter()
        log.info(f"compare: training {name} ({' '.join(method) or 'defaults'})")
        mcfg = method_config(cfg, overrides, method)
        try:
            run_training(mcfg, out_dir / "train" / name)
        except TrainingInfeasible as err:
            failures[name] = str(err)
            log.warning(f"compare: {name} failed: {err}")
        else:
            spec = f"{name}:{out_dir / 'train' / name / CONTROLLER_FILE}"
            if to_container(mcfg.generator) != to_container(cfg.generator):
                own_generator[name] = (mcfg, spec)  # certified under the generator it trained on
            else:
                specs.append(spec)
        seconds[f"train {name}"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    k_max = max(int(cfg.verify.k_max), *(int(k) for k in cfg.compare.table_ks))
    curves = {name: out_dir / "verify" / CURVE_FILE for name in [ANCHOR, *methods]}
    runs = [(cfg, specs, out_dir / "verify")]
    for name, (mcfg, spec) in own_generator.items():
        runs.append((mcfg, [spec], out_dir / f"verify_{name}"))
        curves[name] = out_dir / f"verify_{name}" / CURVE_FILE
    for run_cfg, run_specs, run_dir in runs:
        values = {
            "verify.initial_states": str(states_file), "verify.controllers": run_specs,
            "verify.k_max": k_max,
        }  # fmt: skip
        run_verify(with_values(run_cfg, values), run_dir)
    seconds["verify"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    obs = "camera" if has_camera(task) else "generator"
    every = specs + [spec for _, spec in own_generator.values()]
    run_evaluation(
        with_values(cfg, {"controllers": every, "evaluate.obs": obs}), out_dir / "evaluate"
    )
    seconds["evaluate"] = time.perf_counter() - t0

    table_ks = [int(k) for k in cfg.compare.table_ks]
    rows = comparison_rows(
        [ANCHOR, *methods], curves, out_dir / "evaluate" / "eval_summary.json", table_ks,
        failures, own_generator=list(own_generator),
    )  # fmt: skip
    meta = {
        "task": task.name, "preset": cfg.get("preset_name", "?"), "seed": int(cfg.seed),
        "n": spv_states.shape[0], "delta": float(cfg.verify.delta),
        "episodes": int(cfg.evaluate.episodes), "obs": obs, "seconds": seconds,
    }  # fmt: skip
    report = write_comparison(out_dir, rows, table_ks, meta)
    aggregate = aggregate_seeds(sweep_dir, table_ks, task.name) if sweep_dir else None
    log.info(f"compare: {sum(seconds.values()):.1f} s; report {report}")
    return {"rows": rows, "report": str(report), "aggregate": aggregate, "seconds": seconds}
