# @package _global_
wfs:
  noise_variance: 0.01       # rad^2 per slope
