"""The ``dat-mesh`` command line and the tools it runs: drills, benchmarks and the gain report.
Thin: parse, validate, call the layers below.
"""
