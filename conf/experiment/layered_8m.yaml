# @package _global_
# The layered KF's tables in docs/layered.md: 8 m, the KF on the predictive layered state on the actuator-pitch grid
# (model.oversample=1: n = 1875 cells), 2000 frames; add noise=..., profiler=..., atmosphere.change=... per row.
defaults:
  - override /telescope: 8m
  - override /controller: kf
  - override /model: layered
model:
  oversample: 1
sim:
  steps: 2000
  burn_in: 500
