# @package _global_
# The non-stationary laws side by side on experiment=nonstationary (r0 0.525 -> 0.35 m, wind x1.5 at frame 1500),
# each with the oracle and the estimated profiler (14 jobs).
#   python -m aotorch -m experiment=nonstationary_sweep;  python -m aotorch.report <sweep dir> --plot
defaults:
  - nonstationary
  - override /hydra/sweeper: aotorch_grid
  - override /hydra/launcher: joblib   # one job per core, one thread each (hydra/launcher=basic: one at a time)
hydra:
  sweeper:
    params:
      profiler: oracle,estimated
    grids:
      - controller: integrator
        controller.gain: 0.4
      - controller: kf
        controller.mode: stale,retune
      - controller: etkf,letkf
        controller.members: 64,256
