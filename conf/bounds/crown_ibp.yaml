# CROWN-IBP: IBP intermediate bounds, one CROWN pass on the output.
# Keys are keyword arguments of spvt_rl.bounds.compute_bounds (read as cfg.bounds).
method: crown-ibp
intersect: true          # intersect with IBP and the last activation's range (false: raw CROWN)
smooth_s_shaped: false   # tanh/sigmoid: the relaxation of auto_LiRPA's newest release (midpoint
                         # tangent where valid); false: the classic CROWN one, as the shipped results
max_batch: null          # samples per pass (null: automatic; 256 for MLP chains)
max_spec: null           # neurons per backward pass (null: chosen from memory_budget_mb)
memory_budget_mb: 256    # target size of one coefficient tensor
