# @package _global_
# The paper's section 3.2 set-up: 16 m, 32x32 SH, LETKF with 5x5 domains (25 domains, n_max 98, p_max 288).
defaults:
  - override /model: ar1      # the paper's AR1 model (Q = (1 - a^2) Sigma_phi)
  - override /telescope: 16m
sim:
  steps: 5000
  burn_in: 500
  image_interval: 1000     # residual-phase pictures: 5 per 5000-frame run
