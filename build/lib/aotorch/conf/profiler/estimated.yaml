# Online identification of r0, the wind scale and the WFS noise variance from the POL slopes
# (aotorch/profiler.py: EstimatedProfiler, TurbulenceEstimator). Fields: aotorch/config.py, ProfilerConfig.
name: estimated
