# The paper's AR1 turbulence model, shared by kf, etkf and letkf: phi_{k+1} = a phi_k + v_k,
# Cov v = (1 - a^2) Sigma_phi (Von Karman covariance between actuators, total r0).
ar1: 0.995                 # a, in (0, 1); best of the 8 m sweep 0.98..0.999 (README)
driving_noise: ar1
horizon: 20                # unused by ar1 (the frozen_flow matching horizon, frames)
