# Frozen-flow driving noise (aotorch/turbulence_model.py: FrozenFlowModel), shared by kf, etkf and letkf:
# phi_{k+1} = a phi_k + v_k, Cov v = Q_N, the layers' N-frame frozen-flow increment covariance divided by N.
driving_noise: frozen_flow
ar1: 0.999                 # a: only damps the random walk; 8 m sweep (docs/results.md)
horizon: 20                # N, frames over which the random walk's increments match frozen flow; 8 m sweep
