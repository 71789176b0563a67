# Online identification of r0, the wind scale and the WFS noise variance from the POL slopes, and with
# profiler.layers=true each layer's speed, direction and Cn2 fraction (aotorch/profiler.py: EstimatedProfiler,
# TurbulenceEstimator, LayerVelocityEstimator). Fields: aotorch/config.py, ProfilerConfig.
name: estimated
