name: etkf
members: 64                # ensemble size m >= 2
ar1: ${model.ar1}           # AR1 coefficient a: from the shared model group (conf/model/)
driving_noise: ${model.driving_noise}   # Q: ar1 | frozen_flow (conf/model/)
horizon: ${model.horizon}   # frozen_flow: frames whose increments Q matches
inflation: 1.0             # prior multiplicative inflation rho >= 1
model_noise: 0.0           # rad^2 added to the slope-noise variance in R
collapse_ratio: 1.0e-3     # stop (DivergenceError) if the spread falls below this fraction of its start
divergence_ratio: 100.0    # stop if innovations exceed this multiple of the ensemble's own prediction
sampler: auto              # Von Karman noise sampler: auto | fft | cholesky (same covariance)
noise_localisation: true   # V_{k-1} is independent of y_k: keep it out of the transform (see etkf.py)
