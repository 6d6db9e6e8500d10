"""toothscan acquisition: runs a scan plan on an instrument and records it (docs/acquisition.md).

- :mod:`acquisition.engine`: the run engine and its fault policy;
- :mod:`toothscan.run`: ``run_scan`` with every sink attached (the API behind ``scan``);
- :mod:`acquisition.store`: the SQLite run store (docs/run-store.md);
- :mod:`acquisition.jsonl`, :mod:`toothscan.csvio`: interchange files;
- :mod:`toothscan.progress`, :mod:`toothscan.interrupt`: display and Ctrl-C;
- :mod:`toothscan.instruments`, :mod:`toothscan.simulator.local`: instrument URLs, ``sim://``;
- :mod:`toothscan.cli`, ``acquisition/commands/``: the ``toothscan`` command line.
"""
