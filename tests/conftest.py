import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from glob import glob
from pathlib import Path

import pytest
import torch

from slurm_fixture import slurm  # noqa: F401 - the SLURM test cluster (session scope)


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensors: one intra-op thread is fastest and keeps timings stable on 2 cores."""
    torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------- postgres
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def postgres_url(_postgres_server):
    """A fresh database of a throwaway PostgreSQL server for one test (or, as it is, the
    database of CROWDEXP_TEST_POSTGRES_URL)."""
    return _postgres_server()


@pytest.fixture(scope="session")
def _postgres_server():
    """A throwaway PostgreSQL server on 127.0.0.1 for the session: a function that creates a
    new database and returns its URL."""
    if os.environ.get("CROWDEXP_TEST_POSTGRES_URL"):
        yield lambda: os.environ["CROWDEXP_TEST_POSTGRES_URL"]
        return
    bindir = os.environ.get("CROWDEXP_PG_BIN") or next(
        iter(sorted(glob("/usr/lib/postgresql/*/bin"), reverse=True)), ""
    )
    if not (Path(bindir) / "initdb").exists() or not (Path(bindir) / "pg_ctl").exists():
        pytest.skip(
            "no PostgreSQL server binaries (apt-get install postgresql, or CROWDEXP_PG_BIN)"
        )
    pytest.importorskip("psycopg2", reason="the postgres extra (psycopg2) is not installed")
    root = Path(tempfile.mkdtemp(prefix="crowdexp-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:  # initdb refuses root
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(root)
            pytest.skip("running as root and there is no user postgres to run the server")
        os.chown(root, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = root / "data", _free_port()

    def pg(*args: str) -> None:
        r = subprocess.run([*as_user, *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, f"{args[0]} failed: {r.stdout}{r.stderr}"

    pg(f"{bindir}/initdb", "-D", str(data), "-U", "postgres", "--auth=trust", "--locale=C",
       "-E", "UTF8")  # fmt: skip
    pg(f"{bindir}/pg_ctl", "-D", str(data), "-l", str(root / "server.log"), "-w", "-t", "60",
       "-o", f"-h 127.0.0.1 -p {port} -k {root}", "start")  # fmt: skip
    made = []

    def new_database() -> str:
        name = f"crowdexp_test_{len(made)}"
        pg(f"{bindir}/createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", name)
        made.append(name)
        return f"postgresql://postgres@127.0.0.1:{port}/{name}"

    try:
        yield new_database
    finally:
        subprocess.run([*as_user, f"{bindir}/pg_ctl", "-D", str(data), "-m", "fast", "-w", "stop"],
                       capture_output=True, timeout=120)  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def stub_training(monkeypatch):
    """``crowdexp.runs.train._train`` records each run instead of training it."""
    import crowdexp.runs.train

    runs = []

    def fake(cfg, run_dir, on_iteration=None, stop=None):
        runs.append((cfg, Path(run_dir)))
        return {"run_dir": str(run_dir), "sampled": {}}

    monkeypatch.setattr(crowdexp.runs.train, "_train", fake)
    monkeypatch.delenv("CROWDEXP_TRACEBACK", raising=False)
    return runs
