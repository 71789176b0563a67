# @package _global_
# The paper's section 3.1 set-up: 8 m, 16x16 SH, 5000 frames (10 s) at 500 Hz.
defaults:
  - override /model: ar1      # the paper's AR1 model (Q = (1 - a^2) Sigma_phi)
  - override /telescope: 8m
sim:
  steps: 5000
  burn_in: 500
  image_interval: 1000     # residual-phase pictures: 5 per 5000-frame run
