"""Digital real tooth surface reconstruction (SPEC 4): probe centres in, NURBS model out.

Modules: ``scan`` (input lines, CSV), ``mesh`` (triangulation, inertia normals, closest
points), ``segment`` (region growing), ``nurbs`` (model, fairing, local interpolation),
``deviations`` (against the nominal flank, form terms), ``pipeline`` (the whole method and
its metrics), ``outputs`` (files and report), ``live`` (document-stream consumer),
``synthetic`` (analytic flanks for tests and benchmarks). See docs/reconstruction.md.
"""
