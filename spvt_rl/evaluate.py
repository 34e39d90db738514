"""`python -m spvt_rl.evaluate task=X controllers=[anchor,spvt:path.pt]`: empirical performance.

The paper's protocol: 100 random initial states, 200 steps each, on the task's *true* camera in
the TorchRL env, undiscounted return (path following: r_t = 1 - min(1, |d_t| / beta)). Every
controller starts from the same seeded initial states. Writes into the run directory:

* `eval_returns.csv` - one column per controller, one row per episode;
* `eval_summary.csv` / `eval_summary.md` - mean, std, median, min return and safety violations;
* `eval_returns.png` - box plot of the returns per controller;
* `eval_trajectories.png` - the safety score (e.g. d) over time for a few episodes.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from spvt_rl.config import hydra_command
from spvt_rl.workflows.evaluate import run_evaluation


def run(cfg: DictConfig, out_dir: Path) -> dict[str, dict[str, float]]:
    """Hydra command body (`spvt_rl.workflows.evaluate` does the work)."""
    return run_evaluation(cfg, Path(out_dir))


main = hydra_command(run)

if __name__ == "__main__":
    main()
