"""aotorch: a batched PyTorch engine for Kalman-type adaptive-optics control."""
