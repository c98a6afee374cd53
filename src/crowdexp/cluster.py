"""Running on a cluster (docs/cluster.md): SLURM through Hydra's submitit launcher
(``crowdexp train -m ... hydra/launcher=submitit_slurm``), through dask-jobqueue's
``SLURMCluster`` (``crowdexp run experiment=... backend=slurm``) and as a job array of sweep
workers (``crowdexp sweep ... slurm_array=N``). The ``slurm`` extra installs what they need.
"""

from __future__ import annotations

from typing import Any

try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - hydra is a dependency
    Callback = object  # type: ignore[misc,assignment]


class SubmititLogs(Callback):
    """A Hydra callback (``hydra.callbacks`` in conf/config.yaml): a job of a submitit launcher
    that fails writes its traceback into its log and carries the log files' paths in its error
    (a note on the exception, printed with it where Hydra reports the failed job), so that
    ``crowdexp train -m ... hydra/launcher=submitit_slurm`` names the log of the job that
    failed. Other launchers' jobs are left as they are."""

    def on_job_end(self, config: Any, job_return: Any, **kwargs: Any) -> None:
        from hydra.core.utils import JobStatus

        if job_return.status != JobStatus.FAILED:
            return
        error = job_return._return_value
        logs = submitit_logs()
        if logs and isinstance(error, BaseException):
            import sys
            import traceback

            traceback.print_exception(error, file=sys.stderr)  # into the job's log, too
            sys.stderr.flush()
            error.add_note(f"job log: {logs[1]} (stdout: {logs[0]})")


def submitit_logs() -> tuple[str, str] | None:
    """(stdout, stderr) log paths of the submitit job this process runs, or None."""
    import os

    if "SUBMITIT_FOLDER" not in os.environ:
        return None
    try:
        import submitit

        paths = submitit.JobEnvironment().paths
    except Exception:  # noqa: BLE001 - not a submitit job after all
        return None
    return str(paths.stdout), str(paths.stderr)
