# @package _global_
# The laws of nonstationary_sweep (integrator, KF stale / retune, ETKF and LETKF m = 64, 256, profiler oracle /
# estimated: 14 jobs) on the slow drift of nonstationary_drift (r0 0.525 -> 0.35 m over the run).
#   python -m aotorch -m experiment=nonstationary_drift_sweep;  python -m aotorch.report <sweep dir> --plot
defaults:
  - nonstationary_sweep
  - nonstationary_drift
  - _self_
atmosphere:
  change:
    wind_scale: null       # the step change's wind (nonstationary_sweep's base) is not part of the drift
