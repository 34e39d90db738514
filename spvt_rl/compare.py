"""`python -m spvt_rl.compare task=X preset=quick`: SPVT, the baselines and the ablations on one
task, verified and evaluated together with the anchor; `compare.md` in the run folder.

The steps and files are described in `spvt_rl.workflows.compare`, which does the work. Error
bars come from a multirun over seeds (`-m seed=0,1,2`): the sweep folder's `compare.md` then
shows mean +- std over the finished runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from spvt_rl.config import hydra_command
from spvt_rl.workflows.compare import run_compare


def run(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Hydra command body: see the module docstring."""
    hydra_cfg = HydraConfig.get()
    sweep_dir = Path(hydra_cfg.sweep.dir) if hydra_cfg.mode == RunMode.MULTIRUN else None
    return run_compare(cfg, out_dir, list(hydra_cfg.overrides.task), sweep_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
