"""What a run is asked to do and how it is judged: the scenario schema (TOML validated into
pydantic models), injection plans, the membership timeline (leave, crash, freeze, rejoin,
partition), the tail errors, settling times and verdicts per connected component, and the
warnings a scenario earns before it runs. Built on :mod:`dat_mesh.model`; knows nothing of
the network.
"""
