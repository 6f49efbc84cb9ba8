"""Sans-I/O engines: every decision of the runtime, with no sockets, sleeps or clock reads.

Events go in (a decoded message, a token change, "now"), actions come out (publish, wait,
step done, stalled). One engine per role: an agent's lock-step rounds and real-time ticks, an
agent host's block, the injector's pacing, the supervisor's books. The processes of
:mod:`dat_mesh.procs` drive them over zenoh; the simulated world of :mod:`dat_mesh.sim.world`
drives the very same objects in virtual time.
"""
