"""Figures of the study, written as PNG files.

Every function renders on a `matplotlib.figure.Figure` with the Agg canvas: no pyplot state,
no display needed, safe in worker processes.
"""
