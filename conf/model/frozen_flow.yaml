# Frozen-flow driving noise, shared by kf, etkf and letkf: phi_{k+1} = a phi_k + v_k, Cov v = Q_N, the
# covariance of the configured layers' N-frame frozen-flow increments divided by N (aotorch/controllers/ar1.py).
ar1: 0.999                 # a, in (0, 1): only damps the random walk; 8 m sweep (README)
driving_noise: frozen_flow
horizon: 20                # N, frames over which the random walk's increments match frozen flow; 8 m sweep
