# @package _global_
# The integrator's best gain by Optuna's TPE sampler (hydra-optuna-sweeper, .[optuna]) instead of a hand grid; the
# objective is the coherent energy the app returns. Trials run one after another unless hydra.sweeper.n_jobs > 1
# with a parallel launcher.   python -m aotorch -m experiment=gain_search noise=high [sim.steps=...]
defaults:
  - override /controller: integrator
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe
hydra:
  sweeper:
    direction: maximize
    study_name: integrator_gain
    n_trials: 12
    n_jobs: 1
    sampler:
      seed: 0
      n_startup_trials: 5
    params:
      controller.gain: interval(0.05, 0.9)
