name: 40m
diameter: 40.0             # m
n_subaps: 80             # Shack-Hartmann subapertures per side
pixels_per_subap: 10     # phase pixels per subaperture side
transmission_threshold: 0.6   # minimum illuminated fraction of a valid subaperture, in (0, 1]
