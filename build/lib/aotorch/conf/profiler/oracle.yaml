# The simulator's true turbulence parameters at each frame (aotorch/profiler.py: OracleProfiler): a baseline no
# telescope has. Fields: aotorch/config.py, ProfilerConfig.
name: oracle
