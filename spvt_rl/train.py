"""`python -m spvt_rl.train task=X`: SPVT training, then SPV of the anchor and the trained controller.

The steps and the files a run writes are described in `spvt_rl.workflows.train`, which does the
work.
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
