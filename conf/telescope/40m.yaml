name: 40m
diameter: 40.0             # m
n_subaps: 80             # Shack-Hartmann subapertures per side
pixels_per_subap: 10     # phase pixels per subaperture side
transmission_threshold: 0.6   # minimum illuminated fraction of a valid subaperture, in (0, 1]
domains_per_side: 9      # LETKF partition (paper: 16 m 5x5 -> 25 domains, 40 m 9x9 -> 69 domains)
domain_margin: 1         # LETKF observation margin in subapertures
domain_min_actuators: 5  # LETKF: smaller edge domains merge into a neighbour
dm_fit: minimum_variance   # preset of dm.fit (the lattice evaluation above 1000 actuators)
