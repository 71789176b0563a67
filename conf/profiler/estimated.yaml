# Online identification of r0, the wind scale and the WFS noise variance from the POL slopes, and with
# profiler.layers (true by default with model=layered) each layer's speed, direction and Cn2 fraction
# (aotorch/estimation/profilers.py: EstimatedProfiler; estimators.py, layers.py). Fields: aotorch/config.py,
# ProfilerConfig.
name: estimated
