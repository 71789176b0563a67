# aotorch default: a short, meaningful 8 m closed-loop run (integrator), < 1 min on a 2-core CPU.
defaults:
  - _self_
  - telescope: 8m
  - atmosphere: paper
  - noise: mid
  - controller: integrator
  - model: frozen_flow     # the turbulence model of kf / etkf / letkf: frozen_flow | ar1 (the paper's)
  - experiment: null

wfs:
  noise_variance: 0.1      # rad^2 per slope; set by the noise preset (low|mid|high)
  model: fried             # fried: corner-phase differences (the paper's D) | gradient: mean pixel gradient

dm:
  coupling: 0.3            # influence function value at the neighbouring actuator
  fit: ${telescope.dm_fit}   # phase at actuators -> commands: interpolate | minimum_variance (null: interpolate)

sim:
  steps: 1000              # frames at 500 Hz (0: build the system, write the geometry keys, exit)
  burn_in: 200             # frames excluded from the averages
  seed: 0
  device: cpu              # cpu | cuda | auto
  dtype: float64           # float32 | float64
  log_interval: 100        # frames between host syncs / TensorBoard writes
  image_interval: 500      # frames between residual-phase images (0: none)
  progress: true
  cache_dir: runs/cache    # offline results (Riccati gains) shared by sweeps (relative to the launch dir)

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${telescope.name}_${controller.name}
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
