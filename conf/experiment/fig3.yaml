# @package _global_
# The paper's figure 3 (16 m, noise 0.1, AR1 model): the KF, the global ETKF and the LETKF with its differential
# pistons kept (piston=none) or removed, versus members, seed 0 (16 jobs; sim.seed=0,1,2 on the command line
# sweeps the seeds).   python -m aotorch -m experiment=fig3;  python -m aotorch.report <sweep dir> --plot
defaults:
  - paper_16m
  - override /noise: mid
  - override /hydra/sweeper: aotorch_grid
  - override /hydra/launcher: joblib   # one job per core, one thread each (hydra/launcher=basic: one at a time)
hydra:
  sweeper:
    params:
      sim.seed: 0
    grids:
      - controller: kf
      - controller: etkf
        controller.members: 16,32,64,128,197
      - controller: letkf
        controller.piston: none,remove
        controller.members: 16,32,64,128,197
