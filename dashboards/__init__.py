"""MLflow runs -> pandas -> figures and reports (``tmcl report``).

- :mod:`dashboards.load`: select runs (an experiment, a sweep, run ids) into tidy frames; the one
  place that knows how runs are laid out in MLflow.
- :mod:`dashboards.tables`: results table, seed-averaged assignment tables, config differences, ablations.
- :mod:`dashboards.figures`: the paper's figures (Figs. 3-7) from those frames.
- :mod:`dashboards.context`: context vectors of test-env steps and their PCA embedding (Fig. 6d).
- :mod:`dashboards.report`: OUT_DIR/report.html with the figures and tables beside it.
"""
