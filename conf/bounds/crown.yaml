# Full backward CROWN: intermediate (pre-activation) bounds by CROWN too.
# Keys are keyword arguments of spvt_rl.bounds.compute_bounds (read as cfg.bounds).
method: crown
intersect: true          # intersect with IBP and the last activation's range (false: raw CROWN)
intersect_intermediate: true  # also intersect CROWN pre-activation bounds with IBP (tighter)
smooth_s_shaped: false   # true: the tanh/sigmoid relaxation of auto_LiRPA's newest release (midpoint
                         # tangent where valid; the API's default, tighter on balance); false: the
                         # classic CROWN one, which the shipped results used
max_batch: null          # samples per pass (null: automatic; 256 for MLP chains)
max_spec: null           # neurons per backward pass (null: chosen from memory_budget_mb)
memory_budget_mb: 256    # target size of one coefficient tensor
crown_max_neurons: ${oc.select:task.crown_max_neurons,null}  # task default (drone: 16); layers needing CROWN bounds for more neurons keep IBP (null: no cap)
chain_strategy: auto     # MLP fast path: auto | variables | layers (same bounds up to rounding budgets, different cost)
row_precision: float32   # float32: intermediate-bound products in float32 minus a worst-case
                         # rounding budget (sound, ~1.5x faster); same: the verify dtype
