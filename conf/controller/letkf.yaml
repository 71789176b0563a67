defaults:
  - etkf
  - _self_

name: letkf
domains_per_side: ${telescope.domains_per_side}      # estimation domains per side of the actuator grid
margin: ${telescope.domain_margin}                   # observation region: subapertures around the domain
min_actuators: ${telescope.domain_min_actuators}     # smaller domains merge into a neighbour
piston: remove             # differential pistons between domains: none | remove
piston_in_loop: true       # true: correct the analysed ensemble; false: correct only the command
partitions: 1              # 2: add a partition shifted by half a domain, average the two analyses
taper: null                # optional Gaussian localisation of r_inv (subapertures); null = none
