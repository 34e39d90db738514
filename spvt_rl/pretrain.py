"""`python -m spvt_rl.pretrain task=X`: train (or reuse) the task's anchor controller.

The anchor is the cached `anchor` stage (`spvt_rl.artifacts.anchor`: imitation of the task's
expert, or PPO for the drone). The run directory receives copies of the artifact's
`rollout.json`, `rollout.md`, `rollout_episodes.csv`, `history.csv` and `info.json`, plus
`artifact.txt` (the artifact's folder) and `config.yaml`. Tasks that ship an anchor
(carla_ref) train nothing.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.artifacts.anchor import publish_anchor
from spvt_rl.config import hydra_command


def run(cfg: DictConfig, out_dir: Path) -> Path | None:
    """Build or reuse the anchor stage; copy its summary files into the run directory."""
    return publish_anchor(cfg, out_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
