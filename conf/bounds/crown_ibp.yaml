# CROWN-IBP: IBP intermediate bounds, one CROWN pass on the output.
# Keys are keyword arguments of spvt_rl.bounds.compute_bounds (read as cfg.bounds).
method: crown-ibp
intersect: true          # intersect with IBP and the last activation's range (false: raw CROWN)
max_batch: null          # samples per pass (null: automatic; 256 for MLP chains)
max_spec: null           # neurons per backward pass (null: chosen from memory_budget_mb)
memory_budget_mb: 256    # target size of one coefficient tensor
