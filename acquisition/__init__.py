"""toothscan acquisition: runs a scan plan on an instrument and records it (docs/acquisition.md).

- :mod:`acquisition.engine`: the run engine and its fault policy;
- :mod:`acquisition.run`: ``run_scan`` with every sink attached (the API behind ``scan``);
- :mod:`acquisition.store`: the SQLite run store (docs/run-store.md);
- :mod:`acquisition.jsonl`, :mod:`acquisition.csvio`: interchange files;
- :mod:`acquisition.progress`, :mod:`acquisition.interrupt`: display and Ctrl-C;
- :mod:`acquisition.instruments`, :mod:`acquisition.sim`: instrument URLs, ``sim://``;
- :mod:`acquisition.cli`, ``acquisition/commands/``: the ``toothscan`` command line.
"""
