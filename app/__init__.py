"""toothscan: gear metrology for hypoid and spiral bevel gear flanks.

This package is the application shell (the ``toothscan`` command line, the demo, the run
report, progress and interrupt handling, instrument opening); the domain lives in its
subpackages ``toothscan.geometry``, ``toothscan.drivers``, ``toothscan.simulator``,
``toothscan.acquisition`` and ``toothscan.reconstruct``, which never import the shell.
Keep this file free of imports: every ``import toothscan.<package>`` runs it.
"""
