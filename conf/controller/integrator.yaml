name: integrator
gain: 0.5                  # loop gain g in u_k = u_{k-1} + g R y_k, in (0, 2)
regularisation: 1.0e-3     # Tikhonov weight relative to the largest eigenvalue of M^T M
