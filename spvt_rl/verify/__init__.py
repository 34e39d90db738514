"""Semi-probabilistic verification: closed-loop reachability, statistics, falsification, reports.

`python -m spvt_rl.verify` runs `run(cfg, out_dir)` (see `spvt_rl.verify.command`); libraries use
`reach`, `falsify` and `run_spv` directly.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from spvt_rl.verify.falsify import FalsifyResult, SoundnessError, check_disjoint, falsify
from spvt_rl.verify.reach import ReachResult, action_bounds, reach

if TYPE_CHECKING:
    from omegaconf import DictConfig


def run(cfg: DictConfig, out_dir: Path) -> Any:
    """The `python -m spvt_rl.verify` command (imported lazily: Hydra, tqdm, matplotlib)."""
    from spvt_rl.verify.command import run as _run

    return _run(cfg, out_dir)


def run_spv(*args: Any, **kwargs: Any) -> Any:
    """SPV of several controllers on the same states; see `spvt_rl.verify.command.run_spv`."""
    from spvt_rl.verify.command import run_spv as _run_spv

    return _run_spv(*args, **kwargs)


def main() -> Any:
    """Console-script entry point (`spvt-verify`)."""
    from spvt_rl.config import hydra_command

    return hydra_command(run)()


__all__ = [
    "FalsifyResult",
    "ReachResult",
    "SoundnessError",
    "action_bounds",
    "check_disjoint",
    "falsify",
    "main",
    "reach",
    "run",
    "run_spv",
]
