"""toothscan acquisition: the domain of a run (docs/acquisition.md).

- :mod:`~toothscan.acquisition.documents`: the document stream and :class:`DocumentRouter`;
- :mod:`~toothscan.acquisition.engine`: the run engine and its fault policy;
- :mod:`~toothscan.acquisition.resume`: where a resumed run starts;
- :mod:`~toothscan.acquisition.store`: the run store (docs/run-store.md);
- :mod:`~toothscan.acquisition.jsonl`: JSONL interchange of the document stream.

The command line, progress display and Ctrl-C handling are the application shell's.
"""
