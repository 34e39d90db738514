"""`python -m spvt_rl.verify`: semi-probabilistic verification of one or more controllers.

`run(cfg, out_dir)` is the Hydra command (`spvt_rl.workflows.verify` does the work);
`spvt_rl.verify.spv.run_spv` is the library function behind it, which the training command calls
too, to compare the anchor with the trained controller on the same states. Steps per
controller: K-step reachability of every initial state (chunks, tqdm), falsification of every
state, the soundness cross-check, then the report files.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.verify.report import ControllerSPV
from spvt_rl.workflows.verify import run_verify


def run(cfg: DictConfig, out_dir: Path) -> dict[str, ControllerSPV]:
    """Hydra command body: see the module docstring and `conf/config.yaml: verify`."""
    return run_verify(cfg, Path(out_dir))
