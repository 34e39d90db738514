"""`python -m spvt_rl.verify`: semi-probabilistic verification of one or more controllers.

`run(cfg, out_dir)` is the Hydra command; `run_spv(...)` is the library function behind it (the
training command calls it too, to compare the anchor with the trained controller on the same
states). Steps per controller: K-step reachability of every initial state (chunks, tqdm),
falsification of every state, the soundness cross-check, then the report files.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from torch import Tensor, nn
from tqdm.auto import tqdm

from spvt_rl import atomic
from spvt_rl.config import to_container
from spvt_rl.fit_generator import ensure_generator
from spvt_rl.models.checkpoint import load_module, read_torch_file
from spvt_rl.pretrain import ensure_anchor
from spvt_rl.runtime import make_generator, resolve_device, resolve_dtype
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.verify.falsify import SoundnessError, check_disjoint, falsify
from spvt_rl.verify.reach import (
    check_controller_output,
    check_model_shapes,
    normalise_method,
    reach,
)
from spvt_rl.verify.report import ControllerSPV, write_spv_report
from spvt_rl.verify.split import DEFAULT_MAX_PIECES
from spvt_rl.verify.vacuity import action_widths, dynamics_only_steps

log = logging.getLogger(__name__)

ANCHOR = "anchor"
ASSUMPTION1_FILE = "assumption1.json"


# ---- models --------------------------------------------------------------------------------------
def load_models(cfg: DictConfig, task: Task, need_anchor: bool = True):
    """(generator, anchor) for the task: `verify.generator` (a checkpoint path) when set, else
    its released models when it ships them (`task.pretrained_*`), otherwise the cached pipeline
    stages (fit_generator / pretrain)."""
    path = (cfg.get("verify") or {}).get("generator")
    generator = load_generator_file(path, task) if path else task.pretrained_generator()
    if generator is None:
        generator = ensure_generator(cfg)
    check_model_shapes(task, generator, generator_name=str(path) if path else None)
    anchor = None
    if need_anchor:
        anchor = task.pretrained_anchor()
        if anchor is None:
            anchor = ensure_anchor(cfg)
    return generator, anchor


def load_generator_file(path: str | Path, task: Task) -> nn.Module:
    """A generator checkpoint as `fit_generator` saves it (`verify.generator=.../generator.pt`);
    its folder becomes `artifact_dir`, so `verify.image_eps=auto` reads assumption1.json there."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"verify.generator: file not found: {path}")
    generator = load_module(path)
    latent_dim = getattr(generator, "latent_dim", task.latent_dim)
    if int(latent_dim) != task.latent_dim:
        raise ValueError(
            f"verify.generator {path} has latent size {latent_dim}, task {task.name!r} "
            f"{task.latent_dim}; pass the matching size (+task.params.latent_dim={latent_dim})"
        )
    generator.artifact_dir = path.parent
    generator.latent_bound = float(task.latent_bound)
    return generator


def generator_artifact_dir(task: Task, generator: nn.Module) -> Path | None:
    """Where the generator came from: `generator.artifact_dir` if the stage set it, else the
    task's reference folder."""
    for candidate in (
        getattr(generator, "artifact_dir", None),
        getattr(task, "reference_dir", None),
    ):
        if candidate is not None:
            return Path(candidate)
    return None


def resolve_image_eps(value: Any, task: Task, generator: nn.Module) -> float:
    """A number, or `auto`: `epsilon_linf` from assumption1.json next to the generator."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        folder = generator_artifact_dir(task, generator)
        path = None if folder is None else folder / ASSUMPTION1_FILE
        if path is None or not path.is_file():
            raise FileNotFoundError(
                f"verify.image_eps=auto needs {ASSUMPTION1_FILE} (key epsilon_linf) next to the "
                f"generator ({path or 'generator location unknown'}); run the Assumption-1 "
                "stage first or pass a number"
            )
        data = json.loads(path.read_text())
        if "epsilon_linf" not in data:
            raise ValueError(f"{path} has no key 'epsilon_linf'")
        value = data["epsilon_linf"]
    try:
        eps = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"verify.image_eps must be a number or 'auto', got {value!r}") from None
    if not math.isfinite(eps) or eps < 0:
        raise ValueError(f"verify.image_eps must be a finite number >= 0, got {eps}")
    return eps


def _fallback_arch(cfg: DictConfig, task: Task) -> dict | None:
    arch = getattr(task, "anchor_architecture", None)
    if callable(arch):
        return arch()
    ctrl = to_container(cfg.get("controller")) or {}
    if ctrl.get("kind") == "mlp":
        params = {k: v for k, v in ctrl.items() if k in ("hidden", "batchnorm")}
        return {
            "kind": "mlp_controller",
            "image_shape": list(task.image_shape),
            "action_dim": task.action_dim,
            **params,
        }
    return None


# name=path, or name:path with a name of 2+ characters (so that C:\... stays a path)
_NAMED_SPEC = re.compile(r"^(?:([A-Za-z_][\w.-]*)\s*=|([A-Za-z_][\w.-]+)\s*:)\s*(.+)$")


def parse_controller_specs(specs: Sequence[str] | None) -> list[tuple[str, str | None]]:
    """`[anchor, name=path, name:path, path]` -> [(name, path or None for the task's anchor)].

    On the command line `name=path` needs quotes (`'verify.controllers=[anchor,"b=x.pt"]'`);
    `name:path` does not. A bare path is named after its file stem.
    """
    specs = list(specs or [])
    if not specs:
        return [(ANCHOR, None)]
    out: list[tuple[str, str | None]] = []
    for spec in specs:
        spec = str(spec).strip()
        named = _NAMED_SPEC.match(spec)
        if spec == ANCHOR:
            out.append((ANCHOR, None))
        elif named:
            out.append((named.group(1) or named.group(2), named.group(3).strip()))
        elif "=" in spec:
            raise ValueError(f"verify.controllers entry {spec!r}: expected name=path")
        else:
            out.append((Path(spec).stem, spec))
    names = [n for n, _ in out]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"verify.controllers: duplicate controller names {dupes}; use name=path")
    return out


def load_controllers(
    cfg: DictConfig, task: Task, specs: Sequence[str] | None, anchor: nn.Module | None
) -> dict[str, nn.Module]:
    """Controllers by name (see `parse_controller_specs`), each checked against the task
    before any heavy work: its checkpoint, its input and output shapes, and an output bounded
    to the task's action range."""
    out: dict[str, nn.Module] = {}
    for name, path in parse_controller_specs(specs):
        if path is None:
            if anchor is None:
                raise ValueError("the task's anchor controller was requested but not loaded")
            controller, label = anchor, name
        else:
            controller = load_module(
                path, fallback_arch=_fallback_arch(cfg, task), what="controller checkpoint"
            )
            label = f"{name} ({path})"
        check_model_shapes(task, controller=controller, controller_name=label)
        check_controller_output(controller, task, label)
        out[name] = controller
    return out


# ---- initial states ------------------------------------------------------------------------------
def load_initial_states(path: str | Path, task: Task) -> Tensor:
    """A `.pt` tensor [N, state_dim] in the task's user units -> SI states; refused when not
    finite or outside the support of the task's initial distribution (when it has one)."""
    path = Path(path)
    states = read_torch_file(path, "verify.initial_states file (a tensor [N, state_dim])")
    if not isinstance(states, Tensor) or states.ndim != 2 or states.shape[1] != task.state_dim:
        got = list(states.shape) if isinstance(states, Tensor) else type(states).__name__
        raise ValueError(
            f"verify.initial_states {path} must hold a tensor [N, {task.state_dim}] "
            f"({', '.join(task.state_names)}) in the task's units, got {got}"
        )
    if not states.is_floating_point() or not torch.isfinite(states).all():
        bad = (~torch.isfinite(states)).any(dim=1).nonzero().flatten()[:5].tolist()
        raise ValueError(
            f"verify.initial_states {path} must be finite floating-point values "
            f"({states.dtype}; non-finite rows {bad})"
        )
    si = task.from_user_units(states)
    _check_initial_range(si, task, path)
    return si


def _check_initial_range(states: Tensor, task: Task, path: Path) -> None:
    """Refuse states outside the task's initial-state box (units round-trip slack: 1e-6 of
    the box width): the SPV bound holds for draws from the initial distribution only."""
    box = task.initial_state_bounds()
    if box is None:
        return
    lo, hi = (b.to(torch.float64) for b in box)
    x = states.to(torch.float64)
    slack = 1e-6 * (hi - lo) + 1e-12
    outside = ((x < lo - slack) | (x > hi + slack)).any(dim=1)
    if bool(outside.any()):
        rows = outside.nonzero().flatten()
        first = int(rows[0])
        lo_u = task.to_user_units(lo[None].to(states.dtype))[0].tolist()
        hi_u = task.to_user_units(hi[None].to(states.dtype))[0].tolist()
        value = task.to_user_units(states[first : first + 1])[0].tolist()
        ranges = ", ".join(
            f"{n} in [{a:.6g}, {b:.6g}]" for n, a, b in zip(task.state_names, lo_u, hi_u)
        )
        raise ValueError(
            f"verify.initial_states {path}: {len(rows)} of {len(states)} states lie outside the "
            f"initial distribution of task {task.name!r} ({ranges}, the task's units); row "
            f"{first} is {[round(v, 6) for v in value]}. The SPV lower bound is about states "
            "drawn from that distribution: pass states inside it (or widen the task's range)"
        )


# ---- the library function ----------------------------------------------------------------------
def _prepare(module: nn.Module, dtype: torch.dtype, device: torch.device) -> nn.Module:
    return copy.deepcopy(module).to(device=device, dtype=dtype).eval().requires_grad_(False)


def _chunks(n: int, size: int) -> list[slice]:
    size = max(int(size), 1)
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def verify_controller(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    states: Tensor,
    K: int,
    method: str,
    *,
    image_eps: float = 0.0,
    chunk_size: int = 500,
    bound_options: Mapping[str, Any] | None = None,
    progress: bool = True,
    desc: str = "reach",
    coupled: bool = True,
    reach_options: Mapping[str, Any] | None = None,
) -> np.ndarray:
    """Verified-step counts [N] for point initial states (models already in dtype/device);
    `reach_options` go to `reach` (split_widths, max_pieces)."""
    chunks = _chunks(states.shape[0], chunk_size)
    steps = []
    with tqdm(total=len(chunks) * K, desc=desc, unit="step", disable=not progress) as bar:
        for i, sl in enumerate(chunks):
            bar.set_postfix(chunk=f"{i + 1}/{len(chunks)}")
            s = states[sl]
            result = reach(
                generator, controller, task, s, s, K, method, image_eps, coupled=coupled,
                on_step=lambda _k: bar.update(1), **dict(reach_options or {}),
                **dict(bound_options or {}),
            )  # fmt: skip
            steps.append(result.verified_steps.cpu())
    return torch.cat(steps).numpy()


def falsify_controller(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    states: Tensor,
    K: int,
    *,
    chunk_size: int = 500,
    seed: int = 0,
    progress: bool = True,
    desc: str = "falsify",
    **options: Any,
) -> np.ndarray:
    """First unsafe step per state [N] (-1: no unsafe trajectory found)."""
    out = []
    for i, sl in enumerate(
        tqdm(_chunks(states.shape[0], chunk_size), desc=desc, disable=not progress)
    ):
        res = falsify(generator, controller, task, states[sl], K, seed=seed + i, **options)
        out.append(res.first_unsafe.cpu())
    return torch.cat(out).numpy()


def run_spv(
    generator: nn.Module,
    controllers: Mapping[str, nn.Module],
    task: Task,
    states: Tensor,
    K: int,
    method: str = "crown",
    out_dir: str | Path | None = None,
    *,
    delta: float = 0.05,
    image_eps: float = 0.0,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    chunk_size: int = 500,
    bound_options: Mapping[str, Any] | None = None,
    falsify_options: Mapping[str, Any] | None = None,
    seed: int = 0,
    progress: bool = True,
    settings: Mapping[str, Any] | None = None,
    coupled: bool = True,
    reach_options: Mapping[str, Any] | None = None,
) -> dict[str, ControllerSPV]:
    """SPV of every controller on the same SI initial states [N, state_dim]; writes
    spv_steps.csv, spv_curve.csv, spv_curve.png, summary.md and spv_summary.json into `out_dir`
    (when given). Beside each controller's counts: the run's dynamics-only counts (any action,
    `spvt_rl.verify.vacuity`) and the CROWN / sampled action widths at the states.

    `reach_options` go to `reach` (split_widths, max_pieces). `falsify_options=None` uses the
    defaults; `{"enabled": False}` skips falsification. Raises
    `SoundnessError` (after writing the files) if a verified state is falsified.
    """
    if not controllers:
        raise ValueError("run_spv needs at least one controller")
    if states.ndim != 2 or states.shape[1] != task.state_dim:
        raise ValueError(f"states must be [N, {task.state_dim}], got {tuple(states.shape)}")
    method = normalise_method(method)
    device = torch.device(device)
    states = states.to(device=device, dtype=dtype)
    fopts = dict(falsify_options or {})
    do_falsify = bool(fopts.pop("enabled", True))
    search_dtype = fopts.pop("search_dtype", "float32")
    falsify_chunk = int(fopts.pop("chunk_size", None) or chunk_size)
    if isinstance(search_dtype, str):
        search_dtype = resolve_dtype(search_dtype)
    gen = _prepare(generator, dtype, device)
    t_dyn = time.perf_counter()
    dyn_steps = dynamics_only_steps(task, states, K, reach_options)
    t_dyn = time.perf_counter() - t_dyn
    results: dict[str, ControllerSPV] = {}
    errors: list[str] = []
    for name, controller in controllers.items():
        ctrl = _prepare(controller, dtype, device)
        t0, c0 = time.perf_counter(), time.process_time()
        steps = verify_controller(
            gen, ctrl, task, states, K, method, image_eps=image_eps, chunk_size=chunk_size,
            bound_options=bound_options, progress=progress, desc=f"reach {name}",
            coupled=coupled, reach_options=reach_options,
        )  # fmt: skip
        seconds = {"reach": time.perf_counter() - t0, "reach CPU": time.process_time() - c0}
        t0 = time.perf_counter()
        widths = action_widths(
            gen, ctrl, task, states, method, image_eps=image_eps, chunk_size=chunk_size,
            bound_options=bound_options, seed=seed,
        )  # fmt: skip
        seconds["action widths"] = time.perf_counter() - t0
        first_unsafe = None
        if do_falsify:
            t1, c1 = time.perf_counter(), time.process_time()
            first_unsafe = falsify_controller(
                gen, ctrl, task, states, K, chunk_size=falsify_chunk, seed=seed, progress=progress,
                desc=f"falsify {name}", search_dtype=search_dtype, **fopts,
            )  # fmt: skip
            seconds["falsify"] = time.perf_counter() - t1
            seconds["falsify CPU"] = time.process_time() - c1
            errors += _soundness_errors(name, steps, dyn_steps, first_unsafe)
        results[name] = ControllerSPV(steps, first_unsafe, seconds, dyn_steps, widths)
    if out_dir is not None:
        info = {
            "task": task.name,
            "N (initial states)": states.shape[0],
            "K (horizon)": K,
            "bound method": method,
            "delta": delta,
            "image_eps (L-inf)": image_eps,
            "step bounds": "coupled" if coupled and task.step_coupling() else "interval",
            "state splitting": describe_split(reach_options),
            "dynamics-only reach": f"any action in [-1, 1], interval step, {t_dyn:.2f} s",
            "dtype": str(dtype).replace("torch.", ""),
            "device": str(device),
            "latent box": f"[-{task.latent_bound}, {task.latent_bound}]^{task.latent_dim}",
            **dict(settings or {}),
        }
        if errors:
            info["SOUNDNESS BUG"] = " | ".join(errors)
        write_spv_report(
            out_dir, results, K, delta, info,
            title=f"{task.name}: SPV lower bound ({method}, N={states.shape[0]}, delta={delta})",
        )  # fmt: skip
    if errors:
        raise SoundnessError("\n".join(errors))
    return results


def _soundness_errors(
    name: str, steps: np.ndarray, dyn_steps: np.ndarray, first_unsafe: np.ndarray
) -> list[str]:
    """Witnesses against the controller's counts and against the dynamics-only counts (a
    state verified under any action cannot have an unsafe trajectory under this one)."""
    errors = []
    witnesses = torch.from_numpy(first_unsafe)
    for counts, label in ((steps, name), (dyn_steps, f"the dynamics-only reach ({name})")):
        try:
            check_disjoint(torch.from_numpy(counts), witnesses, label)
        except SoundnessError as err:
            errors.append(str(err))
    return errors


def reach_options(vcfg: Any) -> dict[str, Any]:
    """`reach` options from the verify config: state-box splitting (none by default)."""
    widths = vcfg.get("split_widths")
    if widths is None:
        return {}
    return {
        "split_widths": [None if w is None else float(w) for w in widths],
        "max_pieces": int(vcfg.get("max_pieces", DEFAULT_MAX_PIECES)),
    }


def describe_split(options: Mapping[str, Any] | None) -> str:
    """One summary line for the state splitting that `reach_options` asks for."""
    if not options or options.get("split_widths") is None:
        return "none"
    widths = ", ".join("-" if w is None else f"{w:g}" for w in options["split_widths"])
    most = options.get("max_pieces", DEFAULT_MAX_PIECES)
    return f"pieces at most ({widths}) wide, <= {most} per box and step"


# ---- the command -------------------------------------------------------------------------------
def run(cfg: DictConfig, out_dir: Path) -> dict[str, ControllerSPV]:
    """Hydra command body: see the module docstring and `conf/config.yaml: verify`."""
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

    if vcfg.get("initial_states"):
        states = load_initial_states(vcfg.initial_states, task)
        source = str(vcfg.initial_states)
    else:
        n = int(vcfg.n)
        if n <= 0:
            raise ValueError(f"verify.n must be positive, got {n}")
        states = task.sample_initial_states(n, make_generator(int(vcfg.seed)))
        source = f"{n} i.i.d. draws from the task's initial distribution (seed {vcfg.seed})"

    bounds_cfg = to_container(cfg.bounds) or {}
    method = bounds_cfg.pop("method", "crown")
    bounds_cfg.pop("kind", None)
    K = int(vcfg.k_max)
    results = run_spv(
        generator,
        controllers,
        task,
        states,
        K,
        method,
        out_dir,
        delta=float(vcfg.delta),
        image_eps=image_eps,
        dtype=resolve_dtype(str(vcfg.dtype)),
        device=resolve_device(str(cfg.device)),
        chunk_size=int(vcfg.chunk_size),
        bound_options=bounds_cfg,
        falsify_options=to_container(vcfg.get("falsify")) or {},
        seed=int(vcfg.seed),
        progress=bool(vcfg.get("progress", True)),
        coupled=bool(vcfg.get("coupled_step", True)),
        reach_options=reach_options(vcfg),
        settings={
            "initial states": source,
            "controllers": ", ".join(controllers),
            "bound options": bounds_cfg or "defaults",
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
    print(f"[spvt-rl] verify: wrote {out_dir} in {total:.1f} s")
    for name, r in results.items():
        print(f"[spvt-rl]   {name}: {_result_line(r, K)}")
    return results


def _result_line(r: ControllerSPV, K: int) -> str:
    """Verified (dynamics-only) fractions at a few K and the vacuity verdict, for the console."""
    ks = [k for k in (5, 10, 20, K) if k <= K]
    dyn = r.dynamics_only_steps
    parts = [
        f"K={k}: {np.mean(r.verified_steps >= k):.3f}"
        + ("" if dyn is None else f" ({np.mean(dyn >= k):.3f})")
        for k in dict.fromkeys(ks)
    ]
    verdict = r.vacuity(K)
    text = "verified fraction (dynamics-only) " + ", ".join(parts)
    return text if verdict is None else f"{text}; {verdict.describe()}"
