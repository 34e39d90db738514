"""`python -m spvt_rl.invert task=X`: the empirical check of Assumption 1.

For every held-out real image o = h(s, omega) of the generator's dataset (never seen in training)
projected Adam with restarts searches the latent box for the z minimising ||o - g(s, z)||
(`trainers/inversion.py`). The summary (mean/max MSE, L-inf and L2 residual quantiles) is saved
as `assumption1.json` inside the generator's artifact folder; its `epsilon_linf` (the largest
L-inf residual) is what `verify.image_eps=auto` widens generated images by.

`invert.latent_dims=[2,4,6,8,10,16,32,64]` trains (or reuses) one generator per latent size and
writes `mse_vs_latent_dim.csv/png`, the paper's Assumption-1 figure.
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
