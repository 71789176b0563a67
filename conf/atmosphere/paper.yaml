# Gray et al. (AO4ELT3): Von Karman, three frozen-flow layers, 500 Hz.
name: paper
r0: 0.525                  # m, at the wavelength below
L0: 25.0                   # m
wavelength: 1.654e-6       # m (WFS and science)
speeds: [7.5, 12.5, 15.0]  # m/s
directions: [0.0, 90.0, 45.0]   # deg from +x (not given by the paper)
fractions: [0.5, 0.17, 0.33]    # relative Cn2
frequency: 500.0           # Hz
