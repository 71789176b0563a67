# @package _global_
# A guide-star flux drop at 3 s: the WFS noise variance steps from 0.1 to 1 rad^2 per slope (the turbulence stays).
defaults:
  - override /telescope: 8m
  - override /profiler: estimated   # the laws learn the new noise from their own WFS data (profiler=oracle: the truth)
atmosphere:
  change:
    at_step: 1500
    noise_variance: 1.0
sim:
  steps: 4000
  burn_in: 1600
  image_interval: 0
