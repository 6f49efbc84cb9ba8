"""dat-mesh: robust distributed average tracking as networked processes over Zenoh.

The mathematics (graph algebra, signals, laws, observers, gains) lives in pure array
functions; the reference simulator and the agent processes call the same step function.
"""

__version__ = "0.1.0"
