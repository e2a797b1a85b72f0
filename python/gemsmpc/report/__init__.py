"""Figures and the study report.

Every figure renders on a `matplotlib.figure.Figure` with the Agg canvas: no pyplot state, no
display needed, safe in worker processes.

- `data_figures`: the campaign's data; `model_figures`: the trained models' evaluation;
  `study_figures`: the closed-loop study; `document`: `report.md` and `report.html`;
  `png`: how each of them writes a figure.
"""
