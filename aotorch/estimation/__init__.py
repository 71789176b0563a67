"""What a real AO system knows and learns about the turbulence, and the models the Kalman-type laws share.

* :mod:`.statistics`: running lagged moments and maps of the pseudo-open-loop slopes;
* :mod:`.estimators`: r0, the WFS noise variance and the wind scale from those moments;
* :mod:`.layers`: each layer's velocity and Cn2 fraction from the lagged difference maps;
* :mod:`.profilers`: the oracle (the simulator's truth, a baseline) and the estimated profiler, which tell the
  laws a :class:`aotorch.turbulence.TurbulenceParams`;
* :mod:`.models`: the shared turbulence models (``ar1``, ``frozen_flow``), built once per run;
* :mod:`.samplers`: exact samplers of their stationary covariances.
"""
