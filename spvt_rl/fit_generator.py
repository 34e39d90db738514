"""`python -m spvt_rl.fit_generator task=X`: train (or reuse) the task's perception generator.

The generator is the cached `generator` stage (`spvt_rl.artifacts.generator`: its key, its
files, fine-tuning from another task's generator). The run directory receives copies of the
artifact's `metrics.json`, `generated_vs_real.png` and `history.csv`, `artifact.txt` (the
artifact's folder) and `config.yaml`. Tasks that ship a generator (carla_ref) train nothing.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.artifacts.generator import publish_generator
from spvt_rl.config import hydra_command


def run(cfg: DictConfig, out_dir: Path) -> Path:
    """Build or reuse the generator stage; copy its metrics and PNG into the run directory."""
    return publish_generator(cfg, out_dir)


main = hydra_command(run)

if __name__ == "__main__":
    main()
