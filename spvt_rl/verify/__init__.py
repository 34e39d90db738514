"""Semi-probabilistic verification: closed-loop reachability, statistics, falsification, reports.

Libraries use `reach` and `falsify` from here, and `spvt_rl.verify.spv.run_spv` for SPV of
several controllers. `python -m spvt_rl.verify` (console script `spvt-verify`) is the entry
point `spvt_rl.verify.command`, which this layer never imports.
"""

from __future__ import annotations

from spvt_rl.verify.falsify import FalsifyResult, SoundnessError, check_disjoint, falsify
from spvt_rl.verify.reach import ReachResult, action_bounds, reach

__all__ = [
    "FalsifyResult",
    "ReachResult",
    "SoundnessError",
    "action_bounds",
    "check_disjoint",
    "falsify",
    "reach",
]
