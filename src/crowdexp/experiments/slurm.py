"""Study grids on SLURM through dask-jobqueue's ``SLURMCluster`` (``crowdexp run experiment=...
backend=slurm``, docs/cluster.md): the jobs' resources and the cluster. The ``slurm`` extra
installs dask-jobqueue.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SlurmJobs:
    """The SLURM jobs of a study's Dask workers (``crowdexp run ... backend=slurm``), each job
    ``cores`` single-threaded Dask workers (one run at a time each) with ``memory`` in all, in
    ``partition`` (empty: the cluster's default), for at most ``walltime``; ``extra``: more
    ``#SBATCH`` lines' options (``--account=me``, ``--qos=long``); ``log_dir``: the jobs' logs.
    Anything else (the network interface, a local scratch directory) is dask-jobqueue's own
    configuration (``jobqueue.slurm`` in ``~/.config/dask/jobqueue.yaml`` or
    ``DASK_JOBQUEUE__SLURM__...`` variables)."""

    partition: str = ""
    cores: int = 1
    memory: str = "4GB"
    walltime: str = "24:00:00"
    extra: tuple[str, ...] = ()
    log_dir: str = ""


# a study's runs to run beyond this are queued on the jobs there are (n_jobs=-1)
MAX_SLURM_JOBS = 64


def slurm_jobs_for(n_jobs: int, runs: int, cores: int) -> int:
    """How many SLURM jobs to start: ``n_jobs`` (> 0), else enough for every run to run at once
    (``runs`` / ``cores`` per job, at most :data:`MAX_SLURM_JOBS`), at least one."""
    if n_jobs > 0:
        return n_jobs
    return max(1, min(MAX_SLURM_JOBS, -(-runs // max(cores, 1))))


def slurm_cluster(jobs: SlurmJobs, n: int):
    """A dask-jobqueue ``SLURMCluster`` scaled to ``n`` jobs (submitted now; they connect to the
    scheduler that runs in this process as SLURM starts them)."""
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        from crowdexp.errors import ConfigError

        raise ConfigError(
            "backend=slurm needs dask-jobqueue: pip install 'crowdexp[slurm]'"
        ) from None
    import sys

    options = dict(
        cores=jobs.cores,
        processes=jobs.cores,
        memory=jobs.memory,
        walltime=jobs.walltime,
        job_extra_directives=list(jobs.extra),
        python=sys.executable,
        scheduler_options={"dashboard_address": None},
    )  # fmt: skip  (processes=cores: one thread per worker, one run at a time)
    if jobs.partition:
        options["queue"] = jobs.partition
    if jobs.log_dir:
        options["log_directory"] = jobs.log_dir
    cluster = SLURMCluster(**options)
    cluster.scale(jobs=n)
    return cluster
