# @package _global_
# experiment=fig2, short: 200 frames, two noise levels, members 16 and 64, seeds 0 and 1 (12 jobs;
# docs/usage.md gives its wall time).
defaults:
  - fig2
sim:
  steps: 200
  burn_in: 50
  image_interval: 100
hydra:
  sweeper:
    params:
      noise: mid,high
      sim.seed: 0,1
    grids:
      - controller: kf
      - controller: etkf
        controller.members: 16,64
