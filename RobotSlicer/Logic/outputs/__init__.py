"""What a registration hands on: the transform transferred to grids, volumes and landmarks, and its evaluation.

- :mod:`.transfer` -- displacement fields on image grids (ITK convention), the moving CT warped onto the fixed one,
  the Jacobian determinant and the quality summary (folded share) of a transform.
- :mod:`.evaluation` -- target registration error of landmarks (mean, median, percentiles) and DIR-Lab tables.
- :mod:`.report_figure` -- the report picture of a registration (imports matplotlib: import it only where drawn).
"""
