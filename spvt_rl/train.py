"""`python -m spvt_rl.train task=X`: SPVT training, then SPV of the anchor and the trained controller.

1. Build or reuse the cached stages the task needs (dataset, generator, anchor); tasks that ship
   their models (carla_ref) use them.
2. Split the initial states: SPV states come from their own seeded stream (`train.spv_seed`), or,
   for tasks whose initial distribution is a finite pool (carla_ref's 20,000 states), from a
   held-out part of the pool that training never sees. Training draws from the rest.
3. Train (`trainer=supervised`: imitation + safety on adaptive batches; `trainer=ppo`: PPO +
   safety) with per-epoch checkpoints under the stage cache (`train.resume=true` continues them).
4. Write `controller.pt`, `training.json`, then `spvt_rl.verify.spv.run_spv` on {anchor, spvt}
   with the configured verifier (`bounds` group, `verify.*`): spv_steps.csv, spv_curve.csv,
   spv_curve.png, summary.md; and `results.json` (lower bounds, imitation error, reward).

Every run also writes its SPV states (`spv_states.pt`, task units). A run stopped early
(`train.stop_after`) writes `controller_at_stop.pt` instead of `controller.pt`, so that
`python -m spvt_rl.verify verify.initial_states=<run>/spv_states.pt` can check the controller of
the stopped run on the same held-out states.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from spvt_rl.config import hydra_command
from spvt_rl.workflows.train import run_training


def run(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Hydra command body: see the module docstring (`spvt_rl.workflows.train` does the work)."""
    return run_training(cfg, out_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
