# @package _global_
# Beyond the paper: at 3 s the seeing degrades (r0 0.525 -> 0.35 m) and the wind speeds up by 1.5x.
defaults:
  - override /telescope: 8m
  - override /profiler: estimated   # the laws learn the change from their own WFS data (profiler=oracle: the truth)
atmosphere:
  change:
    at_step: 1500
    r0: 0.35
    wind_scale: 1.5
    ramp_steps: 0
sim:
  steps: 4000
  burn_in: 1600
  image_interval: 500      # residual-phase pictures, one at the change (frame 1500)
