# @package _global_
# The paper's figure 1: the LETKF's estimation domains on the 16 m actuator grid, one observation region with its
# margin, and (controller.partitions=2) the partition shifted by half a domain. A picture, not a loop: sim.steps=0
# builds the system and writes <run dir>/geometry.png and .svg.
#   python -m aotorch experiment=fig1                    16 m, one partition
#   python -m aotorch -m experiment=fig1                 16 m and 40 m, one and two partitions (4 pictures)
defaults:
  - override /telescope: 16m
  - override /controller: letkf
sim:
  steps: 0
  draw_geometry: true
hydra:
  sweeper:
    params:
      telescope: 16m,40m
      controller.partitions: 1,2
