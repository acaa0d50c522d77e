"""Measuring: accuracy metrics and evaluation of sessions, the benchmarks over the demo world and
random worlds, the app's and the live server's cost, sweeps, and Dask tasks to run them on.

May import: everything below the command line (``fieldnav.engine`` and what it may import).
"""
