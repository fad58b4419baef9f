"""The learned sampler: the conditional normalising flow, its encoders and its targets."""
