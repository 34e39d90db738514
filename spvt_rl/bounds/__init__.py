"""Sound, differentiable bound propagation (IBP, CROWN, CROWN-IBP, alpha-CROWN) over torch.fx.

from spvt_rl.bounds import compute_bounds
lb, ub = compute_bounds(module, lower, upper, method="crown")
lb, ub = compute_bounds(module, (z_lo, s_lo), (z_hi, s_hi), method="crown")
"""

from spvt_rl.bounds.api import METHODS, compute_bounds, normalize_method
from spvt_rl.bounds.crown import InputRows
from spvt_rl.bounds.errors import BoundsError, UnsupportedOperationError

__all__ = [
    "METHODS",
    "BoundsError",
    "InputRows",
    "UnsupportedOperationError",
    "compute_bounds",
    "normalize_method",
]
