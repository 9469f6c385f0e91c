"""The reference's baselines as methods of `agents.methods` (one module each)."""
