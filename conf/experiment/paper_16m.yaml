# @package _global_
# The paper's section 3.2 set-up: 16 m, 32x32 SH, LETKF with 5x5 domains (25 domains, n_max 98, p_max 288).
defaults:
  - override /telescope: 16m
sim:
  steps: 5000
  burn_in: 500
  image_interval: 0
