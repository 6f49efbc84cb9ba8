"""Runs in one process: the reference simulator (the compiled kernels over all N agents, the
oracle of every networked test), the seeded simulated world that drives the engines over a
faulty network model in virtual time, and the chaos campaigns that search it for failures.
"""
