"""`python -m spvt_rl.train task=X`: SPVT training, then SPV of the anchor and the trained controller.

1. Build or reuse the cached stages the task needs (dataset, generator, anchor); tasks that ship
   their models (carla_ref) use them.
2. Split the initial states: SPV states come from their own seeded stream (`train.spv_seed`), or,
   for tasks whose initial distribution is a finite pool (carla_ref's 20,000 states), from a
   held-out part of the pool that training never sees. Training draws from the rest.
3. Train (`trainer=supervised`: imitation + safety on adaptive batches; `trainer=ppo`: PPO +
   safety) with per-epoch checkpoints under the stage cache (`train.resume=true` continues them).
4. Write `controller.pt`, `training.json`, then `spvt_rl.verify.command.run_spv` on {anchor, spvt} with the
   configured verifier (`bounds` group, `verify.*`): spv_steps.csv, spv_curve.csv,
   spv_curve.png, summary.md; and `results.json` (lower bounds, imitation error, reward).

Every run also writes its SPV states (`spv_states.pt`, task units). A run stopped early
(`train.stop_after`) writes `controller_at_stop.pt` instead of `controller.pt`, so that
`python -m spvt_rl.verify verify.initial_states=<run>/spv_states.pt` can check the controller of
the stopped run on the same held-out states.
"""

from __future__ import annotations

import json
import math
import shlex
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor, nn

from spvt_rl import atomic
from spvt_rl.config import hydra_command, override_arg, to_container
from spvt_rl.loggers import close_logger, make_logger
from spvt_rl.models.checkpoint import load_checkpoint, load_state_into, save_checkpoint
from spvt_rl.pretrain import ANCHOR_FILE
from spvt_rl.runtime import (
    derived_seed,
    make_generator,
    resolve_device,
    resolve_dtype,
    seed_everything,
)
from spvt_rl.stages import make_stage
from spvt_rl.tasks import make_task
from spvt_rl.tasks.base import Task
from spvt_rl.trainers.curriculum import Curriculum
from spvt_rl.trainers.ppo_safety import PPOSafetySPVT
from spvt_rl.trainers.supervised import AdaptiveSettings, SupervisedSettings, SupervisedSPVT
from spvt_rl.verify import stats
from spvt_rl.verify.command import (
    _fallback_arch,
    load_initial_states,
    load_models,
    reach_options,
    resolve_image_eps,
    run_spv,
)
from spvt_rl.verify.report import vacuity_fields

CONTROLLER_FILE = "controller.pt"
STOPPED_CONTROLLER_FILE = "controller_at_stop.pt"
SPV_STATES_FILE = "spv_states.pt"
CHECKPOINT_FILE = "checkpoint.pt"
RESULTS_FILE = "results.json"
TRAINING_FILE = "training.json"
REPORT_KS = (5, 10, 15, 20, 50)
StateDraw = Callable[[int, torch.Generator], Tensor]

# training-config entries that do not change what is trained (excluded from the checkpoint key)
_NOT_IN_KEY = ("resume", "spv", "spv_seed", "threads", "progress", "stop_after")


# ---- initial states ------------------------------------------------------------------------------
def split_initial_states(cfg: DictConfig, task: Task) -> tuple[StateDraw, Tensor, str]:
    """(training draw, SPV states [N, d], description). The two never share a state."""
    n = int(cfg.verify.n)
    if n < 1:
        raise ValueError(f"verify.n must be positive, got {n}")
    pool = getattr(task, "reference_states", None)
    user_states = cfg.verify.get("initial_states")
    if user_states:
        spv = load_initial_states(user_states, task)
        if pool is not None:
            keep = ~_rows_in(pool, spv)
            return _pool_draw(pool[keep]), spv, f"{user_states} (removed from the training pool)"
        return task.sample_initial_states, spv, f"{user_states}"
    g = make_generator(derived_seed(int(cfg.train.spv_seed), "spv-states"))
    if pool is not None:
        # hold out max(n, train.holdout) states, so that runs verified on fewer states still
        # never train on the states a full-size SPV (the first `holdout`) will use
        held = max(n, int(cfg.train.get("holdout") or 0))
        if held >= pool.shape[0]:
            raise ValueError(f"holding out {held} states leaves none of the pool of {len(pool)}")
        perm = torch.randperm(pool.shape[0], generator=g)
        spv, train = pool[perm[:n]], pool[perm[held:]]
        text = (
            f"{n} of {held} states held out of the task's pool of {pool.shape[0]} (seed "
            f"{cfg.train.spv_seed}); training draws from the other {train.shape[0]}"
        )
        return _pool_draw(train), spv, text
    spv = task.sample_initial_states(n, g)
    text = (
        f"{n} i.i.d. draws from the task's initial distribution (own stream, seed "
        f"{cfg.train.spv_seed}); training states come from the training stream"
    )
    return task.sample_initial_states, spv, text


def _pool_draw(pool: Tensor) -> StateDraw:
    def draw(n: int, generator: torch.Generator) -> Tensor:
        return pool[torch.randint(0, pool.shape[0], (int(n),), generator=generator)].clone()

    return draw


def _rows_in(pool: Tensor, rows: Tensor) -> Tensor:
    """Bool [len(pool)]: pool row equals one of `rows`."""
    keys = {tuple(r) for r in rows.tolist()}
    return torch.tensor([tuple(r) in keys for r in pool.tolist()], dtype=torch.bool)


# ---- models ----------------------------------------------------------------------------------------
def controller_arch(task: Task, anchor: nn.Module, cfg: DictConfig) -> dict[str, Any] | None:
    """The anchor's architecture (the trained controller has the same)."""
    folder = getattr(anchor, "artifact_dir", None)
    if folder is not None:
        payload = load_checkpoint(Path(folder) / ANCHOR_FILE)
        if "arch" in payload:
            return dict(payload["arch"])
    return _fallback_arch(cfg, task)


def load_initial_controller(controller: nn.Module, path: Path) -> None:
    """Start training from a controller checkpoint (e.g. an earlier run's controller.pt)."""
    payload = load_checkpoint(path, "train.init controller checkpoint")
    state = payload.get("state_dict", payload)
    load_state_into(controller, state, path, f"{type(controller).__name__} (the anchor's)")
    print(f"[spvt-rl] train: starting from {path} instead of the anchor")


def _identity(module: nn.Module, task: Task) -> str:
    folder = getattr(module, "artifact_dir", None)
    if folder is not None:
        return Path(folder).name
    return f"{task.name}:{getattr(task, 'reference_dir', 'released')}"


def checkpoint_path(cfg: DictConfig, task: Task, generator: nn.Module, anchor: nn.Module) -> Path:
    """Config-keyed checkpoint location in the stage cache (stable across run directories)."""
    train = {k: v for k, v in (to_container(cfg.train) or {}).items() if k not in _NOT_IN_KEY}
    parts = [
        to_container(cfg.task), train, to_container(cfg.trainer), to_container(cfg.loss),
        to_container(cfg.adaptive), to_container(cfg.curriculum), int(cfg.seed),
        _identity(generator, task), _identity(anchor, task),
    ]  # fmt: skip
    return make_stage(cfg.home, task.name, "spvt-train", *parts).path / CHECKPOINT_FILE


def resolve_resume(cfg: DictConfig, default: Path) -> Path | None:
    value = cfg.train.resume
    if value in (False, None, "false", "False"):
        return None
    if value in (True, "true", "True"):
        return default
    path = Path(str(value))
    return path / CHECKPOINT_FILE if path.is_dir() else path


# ---- evaluation ------------------------------------------------------------------------------------
def imitation_error(
    task: Task, generator: nn.Module, controller: nn.Module, states: Tensor, seed: int
) -> float | None:
    """MSE of controller(g(z, s)) against the expert output (None: the task has no expert)."""
    try:
        target = task.expert_output(states)
    except NotImplementedError:
        return None
    z = task.sample_latent(states.shape[0], make_generator(seed), dtype=states.dtype)
    with torch.no_grad():
        out = controller.eval()(generator.eval()(z, task.condition(states)))
    return float(torch.mean((out - target) ** 2))


def generator_reward(
    task: Task, generator: nn.Module, controller: nn.Module, states: Tensor, steps: int, seed: int
) -> dict[str, float]:
    """Closed loop under g (fresh z each step): mean episode reward and share kept safe."""
    g = make_generator(seed)
    s = states
    total = torch.zeros(states.shape[0], dtype=states.dtype)
    safe = task.is_safe(s)
    with torch.no_grad():
        for _ in range(int(steps)):
            z = task.sample_latent(s.shape[0], g, dtype=s.dtype)
            a = controller(generator(z, task.condition(s)))
            nxt = task.step(s, a)
            total += task.reward(s, a, nxt).to(total.dtype) * safe
            safe = safe & task.is_safe(nxt)
            s = nxt
    return {"mean_episode_reward": float(total.mean()), "safe_episodes": float(safe.float().mean())}


# ---- training --------------------------------------------------------------------------------------
def save_controller(
    path: Path, controller: nn.Module, task: Task, anchor: nn.Module, cfg: DictConfig
) -> Path:
    """The controller with its architecture (a bare state dict when none is known)."""
    arch = controller_arch(task, anchor, cfg)
    if arch is not None:
        return save_checkpoint(path, controller, arch, task=task.name)
    torch.save(controller.state_dict(), path)
    return path


#: command-line override prefixes that verify needs to rebuild the same task and models
_VERIFY_KEYS = ("task", "home", "generator", "controller", "bounds", "device", "seed", "verify.")


def verify_overrides(cfg: DictConfig, task: Task) -> list[str]:
    """The overrides of this run that `spvt_rl.verify` needs too (task, models, bounds), as
    Hydra parses them (`shlex.join` for a shell); `task=<name>` alone outside a Hydra run."""
    given = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    keys = [o.split("=", 1)[0].lstrip("+~") for o in given]
    keep = [
        o
        for o, key in zip(given, keys)
        if key.startswith(_VERIFY_KEYS)
        and key not in ("verify.initial_states", "verify.controllers")
    ]
    if not any(o.startswith("task=") for o in keep):
        keep.insert(0, override_arg("task", task.name))
    ref = cfg.task.get("reference_dir") if "task" in cfg else None
    if ref and not any(o.startswith("task.reference_dir=") for o in keep):
        keep.append(override_arg("task.reference_dir", str(ref)))
    return keep


def _merged(cfg: DictConfig) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for section in ("trainer", "train", "loss"):
        values.update(to_container(cfg.get(section)) or {})
    return values


def build_trainer(
    cfg: DictConfig,
    task: Task,
    generator: nn.Module,
    anchor: nn.Module,
    draw: StateDraw,
    checkpoint: Path,
    logger: Any,
    image_eps: float,
):
    kind = str(cfg.trainer.kind)
    bound_options = to_container(cfg.loss.get("bound_options")) or {}
    if kind == "supervised":
        settings = SupervisedSettings.from_mapping({**_merged(cfg), "image_eps": image_eps})
        curriculum = Curriculum.from_config(to_container(cfg.curriculum), total=settings.epochs)
        return SupervisedSPVT(
            task, generator, anchor, settings,
            AdaptiveSettings.from_mapping(to_container(cfg.adaptive)), curriculum, draw,
            seed=derived_seed(int(cfg.seed), "spvt-train"), checkpoint=checkpoint,
            logger=logger, bound_options=bound_options,
        )  # fmt: skip
    if kind == "ppo":
        return PPOSafetySPVT.from_config(
            cfg, task, generator, anchor, draw, checkpoint=checkpoint, logger=logger,
            image_eps=image_eps, bound_options=bound_options,
        )  # fmt: skip
    raise ValueError(f"unknown trainer.kind {kind!r}; choose supervised or ppo")


def _table(curves: Mapping[str, Any], k_max: int, delta: float) -> dict[str, dict[str, Any]]:
    """results.json fields per controller: verified, Hoeffding, dynamics-only and vacuity."""
    out: dict[str, dict[str, Any]] = {}
    for name, r in curves.items():
        steps = np.asarray(r.verified_steps)
        row = {}
        for k in sorted({*(k for k in REPORT_KS if k <= k_max), k_max}):
            frac = float(np.mean(steps >= k))
            row[f"verified_K{k}"] = frac
            row[f"hoeffding_lb_K{k}"] = float(stats.hoeffding_lb(frac, steps.size, delta))
        out[name] = {**row, **vacuity_fields(r, k_max, delta)}
    return out


def run(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Hydra command body: see the module docstring."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.train.get("threads"):
        torch.set_num_threads(int(cfg.train.threads))
    seed_everything(int(cfg.seed))
    device = resolve_device(str(cfg.device))
    task = make_task(cfg.task)
    generator, anchor = load_models(cfg, task)
    generator, anchor = generator.to(device).eval(), anchor.to(device).eval()
    image_eps = resolve_image_eps(cfg.verify.get("image_eps", 0.0), task, generator)
    draw, spv_states, spv_source = split_initial_states(cfg, task)
    torch.save(task.to_user_units(spv_states).cpu(), out_dir / SPV_STATES_FILE)

    ckpt = checkpoint_path(cfg, task, generator, anchor)
    logger = make_logger(cfg.logger, out_dir, "spvt", hparams=cfg)
    trainer = build_trainer(cfg, task, generator, anchor, draw, ckpt, logger, image_eps)
    if cfg.train.get("init"):
        load_initial_controller(trainer.controller, Path(str(cfg.train.init)))
    resume = resolve_resume(cfg, ckpt)
    if resume is not None:
        if trainer.resume_from(resume):
            print(f"[spvt-rl] train: resuming {resume} at epoch {trainer.epoch}")
        else:
            print(f"[spvt-rl] train: no checkpoint at {resume}; starting from the anchor")
    t_train = time.perf_counter()
    controller = trainer.fit(stop_after=cfg.train.get("stop_after"))
    train_seconds = time.perf_counter() - t_train
    close_logger(logger)
    if not trainer.finished:
        path = save_controller(out_dir / STOPPED_CONTROLLER_FILE, controller, task, anchor, cfg)
        verify_args = [
            *verify_overrides(cfg, task),
            override_arg("verify.initial_states", str(out_dir / SPV_STATES_FILE)),
            override_arg("verify.controllers", ["anchor", f"spvt:{path}"]),
        ]
        print(
            f"[spvt-rl] train: stopped at epoch {trainer.epoch}; resume with train.resume=true, "
            f"or verify this controller on the run's SPV states: python -m spvt_rl.verify "
            + shlex.join(verify_args)
        )
        return {"stopped_at": trainer.epoch, "checkpoint": str(ckpt), "controller": str(path)}

    history = trainer.history
    save_controller(out_dir / CONTROLLER_FILE, controller, task, anchor, cfg)
    atomic.write_text(
        out_dir / TRAINING_FILE,
        json.dumps({"history": history, "checkpoint": str(ckpt)}, indent=1, default=float),
    )

    results: dict[str, Any] = {
        "task": task.name,
        "trainer": str(cfg.trainer.kind),
        "train_seconds": train_seconds,
        "spv_states": spv_source,
        "controllers": {},
    }
    eval_states = spv_states[: min(100, spv_states.shape[0])].to(device)
    for name, ctrl in (("anchor", anchor), ("spvt", controller)):
        entry: dict[str, Any] = {
            "imitation_mse": imitation_error(task, generator, ctrl, spv_states.to(device), 7),
            **generator_reward(task, generator, ctrl, eval_states, task.episode_length, 8),
        }
        results["controllers"][name] = entry

    if bool(cfg.train.spv):
        bounds_cfg = to_container(cfg.bounds) or {}
        method = bounds_cfg.pop("method", "crown")
        bounds_cfg.pop("kind", None)
        k_max = int(cfg.verify.k_max)
        t_spv = time.perf_counter()
        spv = run_spv(
            generator, {"anchor": anchor, "spvt": controller}, task, spv_states, k_max, method,
            out_dir, delta=float(cfg.verify.delta), image_eps=image_eps,
            dtype=resolve_dtype(str(cfg.verify.dtype)), device=device,
            chunk_size=int(cfg.verify.chunk_size), bound_options=bounds_cfg,
            falsify_options=to_container(cfg.verify.get("falsify")) or {},
            seed=int(cfg.verify.seed), progress=bool(cfg.verify.get("progress", True)),
            coupled=bool(cfg.verify.get("coupled_step", True)),
            reach_options=reach_options(cfg.verify),
            settings={
                "initial states": spv_source,
                "training": f"{cfg.trainer.kind}, {trainer.describe()}",
                "training wall time": f"{train_seconds:.1f} s",
            },
        )  # fmt: skip
        results["spv_seconds"] = time.perf_counter() - t_spv
        for name, row in _table(spv, k_max, float(cfg.verify.delta)).items():
            results["controllers"][name].update(row)
    results["total_seconds"] = time.perf_counter() - t_start
    atomic.write_text(out_dir / RESULTS_FILE, json.dumps(results, indent=1))
    _append_summary(out_dir, results)
    _print_results(results)
    return results


def _append_summary(out_dir: Path, results: Mapping[str, Any]) -> None:
    lines = ["", "## SPVT training", ""]
    lines.append(f"- trainer: {results['trainer']}, wall time {results['train_seconds']:.1f} s")
    lines.append(f"- SPV states: {results['spv_states']}")
    lines += ["", "| controller | imitation MSE | episode reward (g) | safe episodes (g) |"]
    lines.append("| --- | --- | --- | --- |")
    for name, r in results["controllers"].items():
        mse = r.get("imitation_mse")
        mse_s = "n/a" if mse is None else f"{mse:.3e}"
        lines.append(
            f"| {name} | {mse_s} | {r['mean_episode_reward']:.2f} | {r['safe_episodes']:.3f} |"
        )
    lines.append(f"\nTotal wall time of `spvt_rl.train`: {results['total_seconds']:.1f} s\n")
    summary = out_dir / "summary.md"
    before = summary.read_text() if summary.is_file() else ""  # none with train.spv=false
    atomic.write_text(summary, before + "\n".join(lines))


def _print_results(results: Mapping[str, Any]) -> None:
    for name, r in results["controllers"].items():
        lbs = ", ".join(
            f"K={k}: {r[f'hoeffding_lb_K{k}']:.3f}" for k in REPORT_KS if f"hoeffding_lb_K{k}" in r
        )
        mse = r.get("imitation_mse")
        print(
            f"[spvt-rl]   {name}: Hoeffding LB {lbs or 'n/a'}; imitation MSE "
            f"{'n/a' if mse is None or math.isnan(mse) else f'{mse:.3e}'}; "
            f"reward {r['mean_episode_reward']:.2f}"
        )


main = hydra_command(run)

if __name__ == "__main__":
    main()
