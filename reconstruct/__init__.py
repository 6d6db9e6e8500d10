"""Digital real tooth surface reconstruction (docs/reconstruction.md §4): probe centres in,
NURBS model out.

Modules: ``scan`` (input lines), ``points_csv`` (the points CSV, docs/csv-format.md),
``mesh`` (triangulation, inertia normals, closest points), ``segment`` (region growing),
``nurbs`` (model, fairing, local interpolation), ``deviations`` (against the nominal flank,
form terms), ``pipeline`` (the whole method and its metrics), ``outputs`` (data files),
``live`` (the model updated line by line), ``synthetic`` (analytic flanks for tests and
benchmarks). It consumes arrays; documents, plots and HTML are the application shell's.
"""
