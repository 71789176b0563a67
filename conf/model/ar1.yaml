# The paper's AR1 turbulence model (aotorch/turbulence_model.py: AR1Model), shared by kf, etkf and letkf:
# phi_{k+1} = a phi_k + v_k, Cov v = (1 - a^2) Sigma_phi (Von Karman covariance between actuators, total r0).
driving_noise: ar1
ar1: 0.995                 # a; best of the 8 m sweep 0.98..0.999 (docs/results.md)
