"""A throwaway single-node SLURM on 127.0.0.1 for the tests (imported by conftest.py).

``slurm`` (session scope): a munge key and ``munged``, a generated ``slurm.conf`` in a temporary
directory (one node, ``localhost``, with this machine's cores; one partition; no cgroups, no
accounting; state and spool directories and free ports of its own), ``slurmctld`` and ``slurmd``
in the foreground (``-D``) in the background, waited for with ``scontrol ping`` and ``sinfo``,
stopped at the end. ``SLURM_CONF`` is exported for the session, so ``sbatch``, ``squeue``,
submitit and dask-jobqueue in the tests (and the jobs they submit) use this cluster.

The binaries are found the way the PostgreSQL fixture finds its: ``CROWDEXP_SLURM_BIN`` (one
directory holding ``slurmctld``, ``slurmd``, ``munged`` and the client commands), else ``PATH``
and ``/usr/sbin``, ``/usr/bin`` (Debian's ``slurm-wlm`` and ``munge``). Without them, or when the
daemons do not start (not root: slurmd needs root to start jobs as the submitting user), the
tests that use it skip with the reason.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "squeue", "scancel", "sinfo", "scontrol")
PARTITION = "debug"


@dataclass
class Slurm:
    """A running test cluster: its config file, directory, partition and binaries."""

    conf: Path
    root: Path
    partition: str
    bindir: dict[str, str]
    cpus: int

    def env(self) -> dict[str, str]:
        return {**os.environ, "SLURM_CONF": str(self.conf)}

    def run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """A client command (``squeue``, ``scancel``, ...) against this cluster."""
        cmd = [self.bindir.get(args[0], args[0]), *args[1:]]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=self.env())
        if check and r.returncode != 0:
            raise AssertionError(f"{' '.join(args)} failed: {r.stdout}{r.stderr}")
        return r

    def jobs(self) -> list[str]:
        """The ids of the jobs queued or running now."""
        return self.run("squeue", "-h", "-o", "%i").stdout.split()

    def wait_idle(self, timeout: float = 120) -> None:
        """Wait until no job is queued or running."""
        end = time.time() + timeout
        while self.jobs():
            if time.time() > end:
                raise AssertionError(f"jobs still queued after {timeout} s: {self.jobs()}")
            time.sleep(0.5)


def find_binaries() -> dict[str, str] | str:
    """name -> path of the daemons and clients, or the reason they are not all there."""
    given = os.environ.get("CROWDEXP_SLURM_BIN")
    search = given or os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/usr/bin"])
    found = {name: shutil.which(name, path=search) for name in (*DAEMONS, *CLIENTS)}
    missing = [name for name, path in found.items() if not path]
    if missing:
        where = f"CROWDEXP_SLURM_BIN={given}" if given else "PATH, /usr/sbin, /usr/bin"
        return (f"no SLURM/munge binaries {missing} in {where} (apt-get install slurm-wlm munge, "
                "or CROWDEXP_SLURM_BIN)")  # fmt: skip
    return found  # type: ignore[return-value]


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def slurm_conf(root: Path, cpus: int, memory: int, ports: list[int], munge_socket: Path) -> str:
    """The slurm.conf of a one-node cluster in ``root`` (its state, spool, logs and pids)."""
    return "\n".join([
        "ClusterName=crowdexp-test",
        "SlurmctldHost=localhost",
        f"SlurmctldPort={ports[0]}",
        f"SlurmdPort={ports[1]}",
        "SlurmUser=root",
        "SlurmdUser=root",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        f"AuthInfo=socket={munge_socket}",
        f"StateSaveLocation={root / 'state'}",
        f"SlurmdSpoolDir={root / 'spool'}",
        f"SlurmctldPidFile={root / 'slurmctld.pid'}",
        f"SlurmdPidFile={root / 'slurmd.pid'}",
        f"SlurmctldLogFile={root / 'slurmctld.log'}",
        f"SlurmdLogFile={root / 'slurmd.log'}",
        "ProctrackType=proctrack/linuxproc",
        "TaskPlugin=task/none",
        "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_Core",
        "SchedulerType=sched/backfill",
        "MpiDefault=none",
        "ReturnToService=2",
        "SlurmctldTimeout=30",
        "SlurmdTimeout=30",
        "KillWait=5",
        "InactiveLimit=0",
        "MinJobAge=60",  # finished jobs stay in squeue's view a minute (no accounting here)
        "SlurmctldDebug=info",
        "SlurmdDebug=info",
        f"NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory} State=UNKNOWN",
        f"PartitionName={PARTITION} Nodes=localhost Default=YES MaxTime=INFINITE State=UP "
        "OverSubscribe=NO",
        "",
    ])  # fmt: skip


def _log_tail(path: Path, n: int = 15) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def start_slurm(root: Path, bins: dict[str, str], procs: list, timeout: float = 60) -> Slurm:
    """Start munged, slurmctld and slurmd for a cluster in ``root`` (their processes appended to
    ``procs``). Raises RuntimeError with the logs' tails if they do not come up."""
    if os.geteuid() != 0:
        raise RuntimeError("not root: slurmd must be root to start jobs")
    for d in ("state", "spool", "munge"):
        (root / d).mkdir(parents=True, exist_ok=True)
    os.chmod(root / "munge", 0o700)
    key = root / "munge" / "munge.key"
    key.write_bytes(secrets.token_bytes(1024))
    os.chmod(key, 0o400)
    munge_socket = root / "munge" / "munge.socket"
    cpus = os.cpu_count() or 1
    # the node's memory a little under the machine's (more would drain it): a job's request
    # (submitit's mem_gb, dask-jobqueue's memory) must fit it
    memory = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20 * 0.9)
    conf = root / "slurm.conf"
    conf.write_text(slurm_conf(root, cpus, memory, _free_ports(2), munge_socket))
    env = {**os.environ, "SLURM_CONF": str(conf)}

    def daemon(name: str, *args: str) -> None:
        log = open(root / f"{name}.out", "w")  # noqa: SIM115 - closed with the process
        procs.append(subprocess.Popen([bins[name], *args], stdout=log, stderr=subprocess.STDOUT,
                                      env=env, start_new_session=True))  # fmt: skip

    daemon("munged", "-F", "--force", f"--key-file={key}", f"--socket={munge_socket}",
           f"--pid-file={root / 'munge' / 'munged.pid'}",
           f"--seed-file={root / 'munge' / 'munged.seed'}",
           f"--log-file={root / 'munge' / 'munged.log'}")  # fmt: skip
    _wait(lambda: munge_socket.exists(), timeout, "munged", root / "munge" / "munged.log", procs)
    daemon("slurmctld", "-D", "-i", "-f", str(conf))
    daemon("slurmd", "-D", "-f", str(conf), "-N", "localhost")
    cluster = Slurm(conf, root, PARTITION, bins, cpus)

    def up() -> bool:
        ping = cluster.run("scontrol", "ping", check=False)
        if "UP" not in ping.stdout:
            return False
        state = cluster.run("sinfo", "-h", "-N", "-o", "%T", check=False).stdout.strip()
        return state.startswith(("idle", "mixed", "allocated"))

    _wait(up, timeout, "slurmctld/slurmd", root / "slurmd.log", procs, root / "slurmctld.log")
    return cluster


def _wait(ready, timeout: float, what: str, *logs_and_procs) -> None:
    logs = [x for x in logs_and_procs if isinstance(x, Path)]
    procs = next((x for x in logs_and_procs if isinstance(x, list)), [])
    end = time.time() + timeout
    while not ready():
        dead = [p.args[0] for p in procs if p.poll() is not None]
        if dead or time.time() > end:
            why = f"exited: {dead}" if dead else f"not up after {timeout:.0f} s"
            raise RuntimeError(f"{what} {why}; " + "; ".join(_log_tail(p) for p in logs))
        time.sleep(0.3)


def stop(procs: list) -> None:
    """Stop the daemons (SIGTERM, then SIGKILL), slurmd first."""
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in reversed(procs):
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


@pytest.fixture(scope="session")
def slurm():
    """A running single-node SLURM for the session (``SLURM_CONF`` exported), or a skip."""
    bins = find_binaries()
    if isinstance(bins, str):
        pytest.skip(bins)
    root = Path(tempfile.mkdtemp(prefix="crowdexp-slurm-"))
    procs: list = []
    try:
        cluster = start_slurm(root, bins, procs)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        stop(procs)
        shutil.rmtree(root, ignore_errors=True)
        pytest.skip(f"SLURM did not start: {e}")
    saved = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = str(cluster.conf)
    try:
        yield cluster
    finally:
        for job in cluster.jobs():
            cluster.run("scancel", job, check=False)
        # the jobs' slurmstepd processes end with their jobs, before slurmd stops
        with contextlib.suppress(AssertionError):
            cluster.wait_idle(30)
        stop(procs)
        if saved is None:
            os.environ.pop("SLURM_CONF", None)
        else:
            os.environ["SLURM_CONF"] = saved
        shutil.rmtree(root, ignore_errors=True)
