# aotorch default: a short, meaningful 8 m closed-loop run (integrator), 1000 frames.
# Every field is declared, with its type, range and meaning, in the schemas of aotorch/config.py (telescope,
# atmosphere, wfs, dm, sim, model) and of each law's module (controller); the files here only choose presets.
defaults:
  - base_config
  - _self_
  - telescope: 8m
  - atmosphere: paper
  - noise: mid
  - controller: integrator
  - model: frozen_flow     # the turbulence model of kf / etkf / letkf: frozen_flow | ar1 (the paper's) | layered (etkf, letkf)
  - profiler: oracle       # how the laws learn r0, wind and noise: oracle (the truth) | estimated (POL slopes)
  - experiment: null

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${telescope.name}_${controller.name}
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${aotorch_dirname:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:     # job folders are named by what changes the physics, not by bookkeeping paths
        exclude_keys: [sim.cache_dir, sim.progress, sim.threads, sim.workers, sim.log_interval, sim.image_interval]
  callbacks:
    sweep_end:              # the count of a sweep's failed jobs, exit 1; its core slots removed (aotorch/callbacks.py)
      _target_: aotorch.callbacks.SweepEnd
  job_logging:              # aotorch's own log lines (build steps, timings) go to <run dir>/__main__.log only
    loggers:
      aotorch:
        level: INFO
        handlers: [file]
        propagate: false
  help:
    app_name: aotorch
    template: |-
      aotorch: batched KF / ETKF / local-ETKF control of a zonal SCAO loop (8, 16, 40 m), Gray et al. 2014.

      Usage: python -m aotorch [group=option ...] [group.field=value ...]     (-m: a multirun sweep)

      ${aotorch_fields:${controller.name}}

      == Examples ==
        python -m aotorch                                          8 m integrator, 1000 frames
        python -m aotorch controller=kf noise=high                 KF at 1 rad^2 per slope
        python -m aotorch controller=letkf telescope=16m controller.members=64
        python -m aotorch -m controller=integrator controller.gain=0.2,0.4,0.6
        python -m aotorch experiment=nonstationary controller=kf controller.mode=retune
        python -m aotorch controller=etkf --help                   the fields of another law
        python -m aotorch.report runs/multirun/<date>/<time>       table + losses vs the KF
        python -m aotorch.bench --help

      == The config these arguments compose ==
      $CONFIG
