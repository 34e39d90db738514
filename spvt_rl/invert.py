"""`python -m spvt_rl.invert task=X`: the empirical check of Assumption 1.

What it measures, where the summary is stored and how `invert.latent_dims` sweeps latent sizes:
`spvt_rl.artifacts.assumption1`, which does the work.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from spvt_rl.artifacts.assumption1 import publish_assumption1
from spvt_rl.config import hydra_command


def run(cfg: DictConfig, out_dir: Path) -> list[dict[str, Any]]:
    """Assumption-1 summaries for the configured generator or a sweep of latent sizes."""
    return publish_assumption1(cfg, out_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
