# The predictive layered frozen-flow state (aotorch/estimation/layered.py: LayeredModel), for kf, etkf and letkf:
# each configured layer on its own grid, moved by its velocity every frame (exact whole-cell shifts, the entering
# lines drawn from the layer's Von Karman conditional law), observed and commanded through the sum of the layers.
driving_noise: layered
oversample: 2              # grid cells per actuator pitch (h = d / 2: interpolation error in tests/test_layered.py)
margin: 4                  # cells beyond the actuator grid on every side (analysed cells + 3 lines: LayeredModel.analysed)
boiling: 0.0               # fraction of each layer's variance renewed per frame (0: the layers are frozen)
refine: null               # the layered KF refines each layer's velocity from its own forecasts and finds a turned layer (null: with profiler=estimated)
refine_window: 300         # frames the refinement averages over (its time constant)
