"""Data generation and training: datasets, the one training loop and its three users."""
