# @package _global_
# experiment=nonstationary_sweep, short: the change at frame 150 of 300, the estimated profiler warmed up in 50
# frames, the ensembles at 64 members only (10 jobs; docs/usage.md
# gives its wall time).
defaults:
  - nonstationary_sweep
atmosphere:
  change:
    at_step: 150
sim:
  steps: 300
  burn_in: 150
  image_interval: 100
profiler:
  warmup: 50
  interval: 25
  window: 50
hydra:
  sweeper:
    grids:
      - controller: integrator
        controller.gain: 0.4
      - controller: kf
        controller.mode: stale,retune
      - controller: etkf,letkf
        controller.members: 64
