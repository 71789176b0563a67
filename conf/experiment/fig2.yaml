# @package _global_
# The paper's figure 2 (8 m, AR1 model): the loss of the ETKF against the KF versus members, at the three noise
# levels, seeds 0-2 (54 jobs).   python -m aotorch -m experiment=fig2;  python -m aotorch.report <sweep dir> --plot
defaults:
  - paper_8m
  - override /hydra/sweeper: aotorch_grid
  - override /hydra/launcher: joblib   # one job per core, one thread each (hydra/launcher=basic: one at a time)
hydra:
  sweeper:
    params:
      noise: low,mid,high
      sim.seed: 0,1,2
    grids:
      - controller: kf
      - controller: etkf
        controller.members: 16,32,64,128,256
