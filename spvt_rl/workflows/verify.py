"""The body of `python -m spvt_rl.verify`: SPV of one or more controllers of a task.

Loads the generator, the anchor (when asked for) and the named controllers
(`spvt_rl.artifacts.models`), draws or reads the initial states (`spvt_rl.verify.states`), runs
`spvt_rl.verify.spv.run_spv` with the configured verifier and appends the wall time to
`summary.md`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from spvt_rl import atomic
from spvt_rl.artifacts.models import ANCHOR, load_controllers, load_models, resolve_image_eps
from spvt_rl.config import to_container
from spvt_rl.runtime import resolve_device, resolve_dtype
from spvt_rl.tasks import make_task
from spvt_rl.verify.falsify import FalsifySettings
from spvt_rl.verify.report import ControllerSPV
from spvt_rl.verify.spv import reach_options, result_line, run_spv
from spvt_rl.verify.states import StateSelection, verification_states

log = logging.getLogger(__name__)


def spv_options(cfg: DictConfig) -> tuple[str, dict[str, Any]]:
    """The bound method and `run_spv`'s keyword options from `cfg.bounds` and `cfg.verify` (the
    verifier's settings, shared by verify and by train's closing SPV)."""
    vcfg = cfg.verify
    bounds = to_container(cfg.bounds) or {}
    method = bounds.pop("method", "crown")
    bounds.pop("kind", None)
    return method, {
        "delta": float(vcfg.delta),
        "dtype": resolve_dtype(str(vcfg.dtype)),
        "chunk_size": int(vcfg.chunk_size),
        "bound_options": bounds,
        "falsification": falsify_settings(vcfg.falsify),
        "seed": int(vcfg.seed),
        "progress": bool(vcfg.get("progress", True)),
        "coupled": bool(vcfg.get("coupled_step", True)),
        "reach_options": reach_options(vcfg),
        "workers": vcfg.get("workers", "auto"),
        "skip_decided": bool(vcfg.skip_decided),
        "skip_saturated": skip_saturated(vcfg),
    }


def falsify_settings(fcfg: DictConfig) -> FalsifySettings | None:
    """`verify.falsify` as the search's settings (None where `enabled` is false)."""
    if not fcfg.enabled:
        return None
    values = to_container(fcfg)
    values.pop("enabled")
    values["search_dtype"] = resolve_dtype(str(values["search_dtype"]))
    return FalsifySettings(**values)


def skip_saturated(vcfg: DictConfig) -> bool:
    """`verify.skip_saturated`, null resolved: on for box reach, off with `split_widths` (a
    saturated state's remaining steps come from its box, not its pieces)."""
    value = vcfg.skip_saturated
    if value is None:
        return vcfg.split_widths is None
    return bool(value)


def run_verify(cfg: DictConfig, out_dir: Path) -> dict[str, ControllerSPV]:
    """SPV as `conf/config.yaml: verify` asks, under `verify.threads` torch threads."""
    threads = cfg.verify.get("threads")
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _run(cfg, Path(out_dir))
    finally:
        torch.set_num_threads(previous)


def _run(cfg: DictConfig, out_dir: Path) -> dict[str, ControllerSPV]:
    vcfg = cfg.verify
    t_start, c_start = time.perf_counter(), time.process_time()
    task = make_task(cfg.task)
    specs = list(vcfg.get("controllers") or [])
    need_anchor = not specs or ANCHOR in [str(s).strip() for s in specs]
    generator, anchor = load_models(cfg, task, need_anchor=need_anchor)
    controllers = load_controllers(cfg, task, specs, anchor)
    image_eps = resolve_image_eps(vcfg.get("image_eps", 0.0), task, generator)
    states, source = verification_states(StateSelection.from_config(cfg), task)

    method, options = spv_options(cfg)
    K = int(vcfg.k_max)
    results = run_spv(
        generator,
        controllers,
        task,
        states,
        K,
        method,
        out_dir,
        image_eps=image_eps,
        device=resolve_device(str(cfg.device)),
        **options,
        settings={
            "initial states": source,
            "controllers": ", ".join(controllers),
            "bound options": options["bound_options"] or "defaults",
            "torch threads": torch.get_num_threads(),
        },
    )
    total = time.perf_counter() - t_start
    summary = Path(out_dir) / "summary.md"
    atomic.write_text(
        summary,
        summary.read_text() + f"\nTotal wall time of the command: {total:.1f} s "
        f"(process CPU time {time.process_time() - c_start:.1f} s; the machine may be shared)\n",
    )
    log.info(f"verify: wrote {out_dir} in {total:.1f} s")
    for name, r in results.items():
        log.info(f" {name}: {result_line(r, K)}")
    return results
