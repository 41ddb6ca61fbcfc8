"""Sweeps: the paper's evaluation grid (experiments x models x held-out subjects x seeds) as
jobs, run one after another (``local``) or on a Ray cluster (``ray``), resumable, aggregated
into the same tables as ``taskgraph cv``.

* :mod:`.config`: the sweep file (TOML or YAML), validated, errors with their line;
* :mod:`.jobs`: expansion into :class:`~.jobs.Job` s and one job's run (``cv.run_cv_job``);
* :mod:`.local` and :mod:`.ray_executor`: the executors (only the latter imports Ray);
* :mod:`.monitor`: the live table of jobs (plain lines when stderr is not a terminal);
* :mod:`.run`: prepare the output, run on an executor, aggregate (``cv.aggregate``).

See docs/sweeps.md.
"""
