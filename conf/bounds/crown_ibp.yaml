# CROWN-IBP: IBP intermediate bounds, one CROWN pass on the output.
# Keys are keyword arguments of spvt_rl.bounds.compute_bounds (read as cfg.bounds).
method: crown-ibp
intersect: true          # intersect with IBP and the last activation's range (false: raw CROWN)
smooth_s_shaped: false   # true: the tanh/sigmoid relaxation of auto_LiRPA's newest release (midpoint
                         # tangent where valid; the API's default, tighter on balance); false: the
                         # classic CROWN one, which the shipped results used
max_batch: null          # samples per pass (null: automatic; 256 for MLP chains)
max_spec: null           # neurons per backward pass (null: chosen from memory_budget_mb)
memory_budget_mb: 256    # target size of one coefficient tensor
