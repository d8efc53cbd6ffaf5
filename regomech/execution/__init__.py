"""Running the cases of a sweep, in modules that import only the ones above them.

- :mod:`~regomech.execution.layout`: the study directory's layout, file names and records;
- :mod:`~regomech.execution.locks`: directory locks (``flock``) and stopping stale engines;
- :mod:`~regomech.execution.status`: completion checks and where each case stands;
- :mod:`~regomech.execution.runner`: one case or one bed in its directory, and its record;
- :mod:`~regomech.execution.local`: choosing the work and the local process pool;
- :mod:`~regomech.execution.slurm_submit`: job arrays on Slurm and reconciling their end.

None of them imports :mod:`regomech.results` or the CLI. :mod:`regomech.executors` re-exports
their names for older callers.
"""
