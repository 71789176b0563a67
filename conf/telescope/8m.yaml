name: 8m
diameter: 8.0             # m
n_subaps: 16             # Shack-Hartmann subapertures per side
pixels_per_subap: 10     # phase pixels per subaperture side
transmission_threshold: 0.5   # minimum illuminated fraction of a valid subaperture, in (0, 1]
