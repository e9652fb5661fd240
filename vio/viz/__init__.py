"""Visualisation: rerun logging (:mod:`vio.viz.rerun_log`) and matplotlib reports (:mod:`vio.viz.plots`).

Both submodules import their heavy dependencies (rerun, matplotlib) lazily, so importing this package
is cheap.
"""
