"""Submitting to SLURM from the command line (docs/cluster.md): the Hydra callback that names a
failed submitit job's log (``crowdexp train -m ... hydra/launcher=submitit_slurm``), and the job
array of sweep workers (``crowdexp sweep ... slurm_array=N``). Study grids on SLURM (dask-jobqueue)
are :mod:`crowdexp.experiments.slurm`. The ``slurm`` extra installs what they need.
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


# --------------------------------------------------------------------- sweeps: a job array
# the options of `crowdexp sweep` that say how it is submitted, not what the workers do
SWEEP_SLURM_KEYS = ("slurm_array", "slurm_partition", "slurm_memory", "slurm_time",
                    "slurm_cpus", "slurm_extra", "slurm_submit", "n_workers", "worker")  # fmt: skip


def sweep_array_script(args: list[str], *, name: str, sweep_dir, workers: int, first: int,
                       partition: str = "", memory: str = "4G", time: str = "24:00:00",
                       cpus: int = 1, extra: tuple[str, ...] = (),
                       cwd: str = "") -> str:  # fmt: skip
    """An ``sbatch`` script of a job array of ``workers`` sweep workers: task k runs
    ``crowdexp sweep ARGS n_workers=1 worker=<first + k>`` (``args``: the command line's, its
    submission options dropped) in ``cwd`` (this directory: the paths of ``args`` are read the
    same in every task, on a shared file system), logs in ``<sweep_dir>/slurm/``."""
    import os
    import shlex
    import sys

    logs = f"{sweep_dir}/slurm"
    kept = [a for a in args if a.split("=", 1)[0].lstrip("+~") not in SWEEP_SLURM_KEYS]
    lines = [
        "#!/bin/bash",
        f"# written by: crowdexp sweep ... slurm_array={workers}; submit: sbatch <this file>",
        f"#SBATCH --job-name=crowdexp-sweep-{name}",
        f"#SBATCH --array=0-{workers - 1}",
        "#SBATCH --ntasks=1",
        f"#SBATCH --cpus-per-task={cpus}",
        f"#SBATCH --mem={memory}",
        f"#SBATCH --time={time}",
        f"#SBATCH --output={logs}/%A_%a.out",
        # a stop (scancel, the time limit) is SIGTERM: the worker marks its trial failed
        # (interrupted) and exits; a resubmitted array continues the studies
        "#SBATCH --signal=B:TERM@60",
    ]
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    lines += [f"#SBATCH {e}" for e in extra]
    command = [sys.executable, "-m", "crowdexp.cli", "sweep", *kept, "n_workers=1"]
    worker = f"worker=$(({first} + SLURM_ARRAY_TASK_ID))"
    lines += [
        "set -euo pipefail",
        f"cd {shlex.quote(cwd or os.getcwd())}",
        f"exec {' '.join(shlex.quote(c) for c in command)} {worker}",
        "",
    ]
    return "\n".join(lines)


def submit(script_path, sbatch: str = "sbatch") -> str:
    """``sbatch SCRIPT``: the job id (a ConfigError naming sbatch's message if it refuses)."""
    import subprocess

    from crowdexp.errors import ConfigError

    try:
        r = subprocess.run([sbatch, "--parsable", str(script_path)], capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    except FileNotFoundError:
        raise ConfigError(
            f"slurm_array: no {sbatch} on PATH (run it on a SLURM login node, or "
            f"slurm_submit=false and submit {script_path} there)"
        ) from None
    if r.returncode != 0:
        raise ConfigError(f"sbatch {script_path} failed: {' '.join(r.stderr.split())}")
    return r.stdout.strip().split(";")[0]
