# @package _global_
wfs:
  noise_variance: 1.0       # rad^2 per slope
