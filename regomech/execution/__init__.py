"""Running the cases of a sweep, in modules that import only the ones above them.

- :mod:`~regomech.execution.layout`: the study directory's layout, file names and records;
- :mod:`~regomech.execution.locks`: directory locks (``flock``) and stopping stale engines;
- :mod:`~regomech.execution.status`: completion checks and where each case stands;
- :mod:`~regomech.execution.runner`: one case or one bed in its directory, and its record;
- :mod:`~regomech.execution.local`: choosing the work and the local process pool;
- :mod:`~regomech.execution.slurm_submit`: job arrays on Slurm and reconciling their end.

- :mod:`~regomech.execution.slurm`: a typed wrapper of sbatch, squeue and sacct;
- :mod:`~regomech.execution.results`: the collected table of a study directory.

None of the runners imports :mod:`regomech.execution.results` or the CLI.
"""
