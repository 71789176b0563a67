# @package _global_
# A slow drift: the seeing degrades from r0 0.525 to 0.35 m over the whole run (no wind change).
defaults:
  - override /telescope: 8m
  - override /profiler: estimated   # the laws learn the drift from their own WFS data (profiler=oracle: the truth)
atmosphere:
  change:
    at_step: 0
    r0: 0.35
    ramp_steps: 4000
sim:
  steps: 4000
  burn_in: 1600
  image_interval: 0
