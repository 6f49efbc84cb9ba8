"""What crosses the network, as functions of bytes: the key-expression layout of a run, the
message schemas and their hostile-first msgpack codec, the sequence guard and drop counters,
and message authentication (per-run pair keys, the sealed envelope). No sockets: the engines,
the simulated world and the transports all use it.
"""
