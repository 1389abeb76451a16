"""Training RISE in plain PyTorch (no MinkowskiEngine): the official dataset layout in, official checkpoints out."""
