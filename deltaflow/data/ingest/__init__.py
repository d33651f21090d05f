"""The one ingest pipeline every source goes through.

* :mod:`.frames`: what a source gives: a :class:`~.frames.LogPlan` (the log's times, names, attributes,
  label rule) and its frames (points, pose, extras).
* :mod:`.writer`: the shared steps of one log: timing and coordinate checks, ground, labels, the poses
  check, the HDF5 file (:func:`~.writer.write_log`).
* :mod:`.attrs`: the typed file attributes and the options of sources without labels.
* :mod:`.driver`: many logs: shards, resume, a worker pool, one typed result per log and one summary.

A new source is one module: it parses its files into a plan and frames, and calls ``write_log`` (one
log) or ``run_logs`` (a folder of logs).
"""
