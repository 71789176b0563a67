# @package _global_
# experiment=fig3, short, on the 8 m telescope (its 3 x 3 LETKF domains): 200 frames, members 16 and 64 (7 jobs;
# docs/usage.md gives its wall time). The ordering of the laws is the figure's; the losses are not the 16 m ones.
defaults:
  - fig3
  - override /telescope: 8m
sim:
  steps: 200
  burn_in: 50
  image_interval: 100
hydra:
  sweeper:
    grids:
      - controller: kf
      - controller: etkf
        controller.members: 16,64
      - controller: letkf
        controller.piston: none,remove
        controller.members: 16,64
