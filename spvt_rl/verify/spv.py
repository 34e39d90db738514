"""Semi-probabilistic verification of controllers on a set of initial states (`run_spv`).

Steps per controller: K-step reachability of every initial state (chunks, tqdm), the
dynamics-only reach and action widths beside it, falsification of every state, the soundness
cross-check, then the report files (`spvt_rl.verify.report`).
"""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from spvt_rl.tasks.base import Task
from spvt_rl.verify.falsify import FalsifySettings, SoundnessError, check_disjoint, falsify
from spvt_rl.verify.reach import normalise_method, reach
from spvt_rl.verify.report import ControllerSPV, write_spv_report
from spvt_rl.verify.split import DEFAULT_MAX_PIECES
from spvt_rl.verify.vacuity import action_widths, dynamics_only_steps

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
DEFAULT_FALSIFICATION = FalsifySettings()  # run_spv's search unless told otherwise


def _prepare(module: nn.Module, dtype: torch.dtype, device: torch.device) -> nn.Module:
    return copy.deepcopy(module).to(device=device, dtype=dtype).eval().requires_grad_(False)


def _chunks(n: int, size: int) -> list[slice]:
    size = max(int(size), 1)
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def resolve_workers(workers: int | str | None, n_chunks: int, device: torch.device | str) -> int:
    """Processes for the reach chunks: `auto` (or None) is one per torch thread on a CPU (on
    2 cores, two single-thread processes bound lane-sized batches ~1.4x faster than one
    two-thread process, whose small products barely use the second core), capped by the
    chunks and the cores;
    always 1 on a GPU. An integer is taken as asked (at least 1)."""
    if workers is None or str(workers).lower() == "auto":
        if torch.device(device).type != "cpu":
            return 1
        return max(1, min(torch.get_num_threads(), n_chunks, os.cpu_count() or 1))
    message = f"verify.workers must be an integer >= 1 or 'auto', got {workers!r}"
    if isinstance(workers, bool) or (isinstance(workers, float) and not workers.is_integer()):
        raise ValueError(message)
    try:
        count = int(workers)
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if count < 1:
        raise ValueError(message)
    return count


@contextmanager
def reach_pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """`workers` spawned processes for reach chunks (None for one: work stays in this process),
    with torch's threads shared out among them. Spawned, not forked: a forked child of a
    process that has run OpenMP regions may hang. Each child imports the package once (~7 s
    here), so one pool serves all controllers of a run."""
    if workers <= 1:
        yield None
        return
    threads = max(1, torch.get_num_threads() // workers)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        workers, mp_context=context, initializer=_start_worker, initargs=(threads, os.getpid())
    ) as pool:
        yield pool


def _start_worker(threads: int, parent: int) -> None:
    """A pool process: its share of torch's threads, and (on Linux) a SIGTERM when the parent
    dies, so a killed verify does not leave its reach processes computing."""
    torch.set_num_threads(threads)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):  # no prctl in this libc: the old behaviour
            return
        if os.getppid() != parent:  # the parent died before the request: stop now
            os._exit(1)


def verify_controller(*args: Any, **options: Any) -> np.ndarray:
    """Verified-step counts [N] for point initial states: `reach_counts(generator,
    controller, task, states, K, method, ...)` without the widths (models already in
    dtype/device). With a pool and a CPU batch the chunks run in its processes; every chunk's
    counts are the same as in this process (same arithmetic, same order within a chunk)."""
    return reach_counts(*args, **options)[0]


def reach_counts(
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
    pool: ProcessPoolExecutor | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """`verify_controller`'s counts [N], the width of each state's step-0 action box [N]
    (max over action dimensions; NaN where the reach bounded no step 0: an unsafe initial
    box, or a state the dynamics decided first) and the number of boxes (or pieces) the
    bound passes bounded in all (`ReachResult.boxes_bounded`). The step-0 box is the bound
    method's action box at the point state, the one the certificate starts from, so
    `action_widths` reuses it instead of bounding every state again."""
    chunks = _chunks(states.shape[0], chunk_size)
    options = {**dict(reach_options or {}), **dict(bound_options or {})}
    job = (generator, controller, task, K, method, image_eps, coupled, options)
    if pool is not None and len(chunks) > 1 and states.device.type == "cpu":
        parts = [states[sl] for sl in chunks]
        parts = _in_pool(pool, _reach_chunk, job, parts, progress, desc, per_part=K)
    else:
        parts = []
        with tqdm(total=len(chunks) * K, desc=desc, unit="step", disable=not progress) as bar:
            for i, sl in enumerate(chunks):
                bar.set_postfix(chunk=f"{i + 1}/{len(chunks)}")
                parts.append(_reach_chunk(job, states[sl], on_step=lambda _k: bar.update(1)))
    steps, widths = (np.concatenate([p[j] for p in parts]) for j in (0, 1))
    return steps, widths, sum(p[2] for p in parts)


def _reach_chunk(
    job: tuple, s: Tensor, on_step: Callable[[int], None] | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """One chunk's verified-step counts, step-0 action widths and boxes bounded (here or in
    a pool process)."""
    generator, controller, task, K, method, image_eps, coupled, options = job
    result = reach(
        generator, controller, task, s, s, K, method, image_eps, coupled=coupled,
        on_step=on_step, **options,
    )  # fmt: skip
    if K > 0:
        width = (result.action_upper[0] - result.action_lower[0]).amax(dim=1)
        width = torch.where(result.propagated[1], width, float("nan"))
    else:
        width = torch.full_like(s[:, 0], float("nan"))
    bounded = int(result.boxes_bounded.sum())
    return result.verified_steps.cpu().numpy(), width.cpu().numpy(), bounded


def _in_pool(
    pool: ProcessPoolExecutor,
    work: Callable,
    job: tuple,
    parts: list,
    progress: bool,
    desc: str,
    per_part: int,
    unit: str = "step",
) -> list:
    """`work(job, part)` for every part in the pool, results in the parts' order; the bar
    advances by `per_part` per finished part."""
    out: list = [None] * len(parts)
    with tqdm(total=len(parts) * per_part, desc=desc, unit=unit, disable=not progress) as bar:
        futures = {pool.submit(work, job, part): i for i, part in enumerate(parts)}
        for future in as_completed(futures):
            out[futures[future]] = future.result()
            bar.update(per_part)
    return out


def falsify_controller(
    generator: nn.Module,
    controller: nn.Module,
    task: Task,
    states: Tensor,
    K: int,
    settings: FalsifySettings | None = None,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "falsify",
    pool: ProcessPoolExecutor | None = None,
) -> np.ndarray:
    """First unsafe step per state [N] (-1: no unsafe trajectory found), searched in chunks of
    `settings.chunk_size` states (None: 500). Chunk i searches with seed `seed + i`, so the
    witnesses are the same with or without a `pool`."""
    settings = settings or FalsifySettings()
    chunks = _chunks(states.shape[0], settings.chunk_size or 500)
    job = (generator, controller, task, K, seed, settings)
    parts = [(i, states[sl]) for i, sl in enumerate(chunks)]
    if pool is not None and len(chunks) > 1 and states.device.type == "cpu":
        out = _in_pool(pool, _falsify_chunk, job, parts, progress, desc, per_part=1, unit="chunk")
    else:
        out = [_falsify_chunk(job, part) for part in tqdm(parts, desc=desc, disable=not progress)]
    return np.concatenate(out)


def _falsify_chunk(job: tuple, part: tuple[int, Tensor]) -> np.ndarray:
    """One chunk's first unsafe steps (here or in a pool process)."""
    generator, controller, task, K, seed, settings = job
    index, s = part
    res = falsify(generator, controller, task, s, K, settings, seed=seed + index)
    return res.first_unsafe.cpu().numpy()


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
    falsification: FalsifySettings | None = DEFAULT_FALSIFICATION,
    seed: int = 0,
    progress: bool = True,
    settings: Mapping[str, Any] | None = None,
    coupled: bool = True,
    reach_options: Mapping[str, Any] | None = None,
    workers: int | str | None = 1,
    skip_decided: bool = True,
    skip_saturated: bool = False,
) -> dict[str, ControllerSPV]:
    """SPV of every controller on the same SI initial states [N, state_dim]; writes
    spv_steps.csv, spv_curve.csv, spv_curve.png, summary.md and spv_summary.json into `out_dir`
    (when given). Beside each controller's counts: the run's dynamics-only counts (any action,
    `spvt_rl.verify.vacuity`) and the CROWN / sampled action widths at the states.

    `reach_options` go to `reach` (split_widths, max_pieces); `workers` processes share the
    reach chunks (`resolve_workers`: `auto` is one per torch thread on a CPU).
    `skip_decided` (`reach(stop_when_decided=True)`): a state that the dynamics-only reach
    verifies for all K steps, from its initial point or from its controller box at some step,
    is safe under *any* action sequence, so under every controller: it counts K and is bounded
    no further. Sound; the same certificate or a
    better one, at a fraction of the cost where the dynamics decide many states.
    `skip_saturated` (`reach(stop_when_saturated=True)`): a state whose action box is the
    whole output range counts its remaining steps by the dynamics-only reach (sound; see
    `reach`; for controllers whose bounds saturate: carla_ref's, diffusion generators).
    `falsification`: the search's budget (None skips falsification; a `chunk_size` of None
    searches in the reach's chunks). Raises
    `SoundnessError` (after writing the files) if a verified state is falsified.
    """
    if not controllers:
        raise ValueError("run_spv needs at least one controller")
    if states.ndim != 2 or states.shape[1] != task.state_dim:
        raise ValueError(f"states must be [N, {task.state_dim}], got {tuple(states.shape)}")
    method = normalise_method(method)
    device = torch.device(device)
    states = states.to(device=device, dtype=dtype)
    if falsification is not None and falsification.chunk_size is None:
        falsification = dataclasses.replace(falsification, chunk_size=chunk_size)
    gen = _prepare(generator, dtype, device)
    n_workers = resolve_workers(workers, len(_chunks(states.shape[0], chunk_size)), device)
    t_dyn = time.perf_counter()
    dyn_steps = dynamics_only_steps(task, states, K, reach_options)
    t_dyn = time.perf_counter() - t_dyn
    decided_at_start = int((dyn_steps >= K).sum())  # what reach's stop_when_decided drops first
    results: dict[str, ControllerSPV] = {}
    errors: list[str] = []
    with reach_pool(n_workers) as pool:
        for name, controller in controllers.items():
            ctrl = _prepare(controller, dtype, device)
            t0, c0 = time.perf_counter(), time.process_time()
            steps, first_widths, n_bounded = reach_counts(
                gen, ctrl, task, states, K, method, image_eps=image_eps, chunk_size=chunk_size,
                bound_options=bound_options, progress=progress, desc=f"reach {name}",
                coupled=coupled, pool=pool,
                reach_options={**dict(reach_options or {}), "stop_when_decided": skip_decided,
                              "stop_when_saturated": skip_saturated},
            )  # fmt: skip
            seconds = {"reach": time.perf_counter() - t0}
            if pool is None:  # (the pool's processes' CPU time is not this process's)
                seconds["reach CPU"] = time.process_time() - c0
            t0 = time.perf_counter()
            widths = action_widths(
                gen, ctrl, task, states, method, image_eps=image_eps, chunk_size=chunk_size,
                bound_options=bound_options, seed=seed, bounded=first_widths,
            )  # fmt: skip
            seconds["action widths"] = time.perf_counter() - t0
            first_unsafe = None
            if falsification is not None:
                t1, c1 = time.perf_counter(), time.process_time()
                first_unsafe = falsify_controller(
                    gen, ctrl, task, states, K, falsification, seed=seed, progress=progress,
                    desc=f"falsify {name}", pool=pool,
                )  # fmt: skip
                seconds["falsify"] = time.perf_counter() - t1
                if pool is None:
                    seconds["falsify CPU"] = time.process_time() - c1
                errors += _soundness_errors(name, steps, dyn_steps, first_unsafe)
            results[name] = ControllerSPV(
                steps, first_unsafe, seconds, dyn_steps, widths, boxes_bounded=n_bounded
            )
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
            "states the dynamics decide": (
                f"{decided_at_start} of {len(dyn_steps)} verified for all K = {K} steps under "
                "any action: count K, no controller reach (and states whose box the dynamics "
                "alone keep safe to step K are bounded no further; with splitting, pieces too)"
                if skip_decided
                else "not skipped (every state's controller reach is bounded)"
            ),
            "saturated action boxes": (
                "the whole output range: remaining steps from the dynamics-only reach"
                if skip_saturated
                else "bounded like the rest"
            ),
            "dtype": str(dtype).replace("torch.", ""),
            "device": str(device),
            "reach processes": n_workers,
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


def result_line(r: ControllerSPV, K: int) -> str:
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
