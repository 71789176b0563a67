# @package _global_
wfs:
  noise_variance: 0.1       # rad^2 per slope
