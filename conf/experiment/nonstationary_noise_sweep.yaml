# @package _global_
# The laws of nonstationary_sweep (14 jobs) on the guide-star flux drop of nonstationary_noise (WFS noise
# variance 0.1 -> 1 at frame 1500, the turbulence unchanged).
#   python -m aotorch -m experiment=nonstationary_noise_sweep;  python -m aotorch.report <sweep dir> --plot
defaults:
  - nonstationary_sweep
  - nonstationary_noise
  - _self_
atmosphere:
  change:
    r0: null               # the step change's seeing and wind (nonstationary_sweep's base) stay as they are
    wind_scale: null
