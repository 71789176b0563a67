name: kf
ar1: ${model.ar1}           # AR1 coefficient a: from the shared model group (conf/model/)
driving_noise: ${model.driving_noise}   # Q: ar1 | frozen_flow (conf/model/)
horizon: ${model.horizon}   # frozen_flow: frames whose increments Q matches
model_noise: 0.0           # rad^2 added to the slope-noise variance in R (aliasing / fitting model error)
mode: stale                # non-stationary turbulence: stale (keep the first gain) | retune (re-solve)
retune_tolerance: 0.02     # retune: re-solve once r0^(-5/3) or the model's rate (ar1: 1 - a, frozen_flow: wind) moved more
tol: 1.0e-10               # relative convergence of the doubling Riccati solver
max_iter: 60
