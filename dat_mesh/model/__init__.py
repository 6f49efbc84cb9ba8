"""The mathematics of the paper as pure functions of arrays: the graph algebra (Laplacian,
incidence, components), the reference signals and disturbance exosystems (eq. 7, 48-50), the
arithmetic of one round (kernels: eq. 5, 6, 8, 24, 25 and Remark 11), the registry of laws,
and the gain conditions of Theorems 1 and 2 (alpha bound, LMIs 11 and 26). No clock, no I/O,
no knowledge of scenarios, messages or processes: the simulator and every agent call these.
"""
