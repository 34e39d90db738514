# Interval bound propagation: cheapest and loosest; no linear relaxation.
# Keys are keyword arguments of spvt_rl.bounds.compute_bounds (read as cfg.bounds).
method: ibp
max_batch: null          # samples per pass (null: automatic; 256 for MLP chains)
