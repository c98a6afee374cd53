"""crowdexp on SLURM, against a real single-node SLURM (the ``slurm`` fixture,
tests/slurm_fixture.py: slurmctld and slurmd on 127.0.0.1; the tests skip where it cannot start):
``crowdexp train -m`` through Hydra's submitit launchers, a study grid through dask-jobqueue's
SLURMCluster (``crowdexp run backend=slurm``), the sweep's workers as a job array sharing one
PostgreSQL study, and a job killed with ``scancel`` that resumes when resubmitted.

Every command runs in its own process (``python -m crowdexp.cli``), as a user's would, with
``SLURM_CONF`` of the test cluster in its environment; its jobs inherit that environment
(``sbatch --export=ALL``, SLURM's default), so they run this checkout's crowdexp.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slurm

SRC = Path(__file__).resolve().parents[1] / "src"
TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip
# submitit_slurm's defaults ask for 4 GB and an hour: the test jobs ask for little
SUBMITIT_SMALL = ["hydra.launcher.mem_gb=1", "hydra.launcher.timeout_min=10",
                  "hydra.launcher.cpus_per_task=1"]  # fmt: skip


def crowdexp(*args: str, cwd: Path, env: dict | None = None, timeout: float = 300):
    """``python -m crowdexp.cli ARGS`` in ``cwd``; the CompletedProcess."""
    environ = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(SRC), *filter(None, [os.environ.get("PYTHONPATH")])])}  # fmt: skip
    environ.update(env or {})
    return subprocess.run([sys.executable, "-m", "crowdexp.cli", *args], cwd=cwd, env=environ,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def expected_dir(*overrides: str) -> Path:
    """A run's directory below out_root by crowdexp's run-directory rule."""
    from crowdexp.compose import compose_run
    from crowdexp.runs.identity import run_directory

    cfg = compose_run([*TINY, *overrides])
    return run_directory(cfg).relative_to(Path(cfg.out_root))


def summaries(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("summary.json") if ".submitit" not in p.parts)


def test_the_fixture_runs_a_batch_job(slurm, tmp_path):
    out = tmp_path / "hello.txt"
    r = slurm.run(
        "sbatch", "--parsable", "-c", "1", "-o", str(out), "--wrap", "echo hello $SLURM_JOB_ID"
    )
    job = r.stdout.strip().split(";")[0]
    slurm.wait_idle(60)
    assert out.read_text().split() == ["hello", job]


# imported by the jobs of a test (PYTHONPATH): the run of seed 1 fails in its job
FAIL_SEED_1 = """
import os

if os.environ.get("SUBMITIT_EXECUTOR") and os.environ.get("CROWDEXP_TEST_FAIL_SEED"):
    import crowdexp.runs.train as _train

    _real = _train.train

    def _failing(cfg):
        if cfg.seed == int(os.environ["CROWDEXP_TEST_FAIL_SEED"]):
            raise RuntimeError("injected failure of this seed")
        return _real(cfg)

    _train.train = _failing
"""


def _launcher(request, launcher: str) -> list[str]:
    """The launcher's small-job settings; submitit_slurm needs the test cluster."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="the slurm extra")
    if launcher == "submitit_slurm":
        request.getfixturevalue("slurm")
        return [f"hydra/launcher={launcher}", *SUBMITIT_SMALL]
    return [f"hydra/launcher={launcher}", "hydra.launcher.timeout_min=10"]


@pytest.mark.parametrize("launcher", ["submitit_slurm", "submitit_local"])
def test_a_two_seed_multirun_through_submitit_lands_in_the_joblib_run_directories(
    request, launcher, tmp_path
):
    """The same run directories as the default joblib launcher gives, one per seed, each with
    its summary; submitit's own files stay under hydra.sweep.dir/.submitit."""
    chosen = _launcher(request, launcher)
    r = crowdexp("train", "-m", "seed=0,1", *chosen, *TINY,
                 f"hydra.sweep.dir={tmp_path / 'sweep'}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    runs = summaries(tmp_path / "sweep")
    names = sorted(p.name.split("-")[0] for p in runs)
    assert names == ["seed0", "seed1"], runs  # two runs, none twice, none lost
    # the directories crowdexp's rule gives each run (those of the default joblib launcher)
    assert {p.relative_to(tmp_path / "sweep") for p in runs} == {
        expected_dir(f"seed={k}") for k in (0, 1)
    }
    for run in runs:
        s = json.loads((run / "summary.json").read_text())
        assert Path(s["run_dir"]).resolve() == run.resolve()
    assert (tmp_path / "sweep" / ".submitit").is_dir()


def test_a_refused_multirun_submits_nothing(slurm, tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="the slurm extra")
    before = slurm.jobs()
    r = crowdexp("train", "-m", "seed=0,1", "hydra/launcher=submitit_slurm", *TINY,
                 "ppo.lr=-1", f"hydra.sweep.dir={tmp_path / 'sweep'}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "ppo.lr" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "sweep").exists() and slurm.jobs() == before


def test_a_failed_submitit_job_is_reported_with_its_log(request, tmp_path):
    """Exit status 1, the error and the job's log path on stderr; the log holds the traceback;
    the other seed's run is finished."""
    chosen = _launcher(request, "submitit_slurm")
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(FAIL_SEED_1)
    path = os.pathsep.join([str(inject), str(SRC)])
    env = {"PYTHONPATH": path, "CROWDEXP_TEST_FAIL_SEED": "1"}
    r = crowdexp("train", "-m", "seed=0,1", *chosen, *TINY, f"hydra.sweep.dir={tmp_path / 'sw'}",
                 cwd=tmp_path, env=env)  # fmt: skip
    assert r.returncode == 1, r.stderr[-3000:]
    assert "injected failure of this seed" in r.stderr
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("job log: ")]
    log = Path(line.split()[2])
    assert log.is_relative_to(tmp_path / "sw" / ".submitit") and log.name.endswith("_log.err")
    assert "injected failure of this seed" in log.read_text()
    assert [p.name.split("-")[0] for p in summaries(tmp_path / "sw")] == ["seed0"]


STUDY_TINY = ["ppo.iterations=1", "ppo.epochs=1", "max_steps=10", "ppo.num_envs=1",
              "eval_episodes=1", "ppo.minibatch_size=512"]  # fmt: skip
SMALL_GRID = ["scenario=circle6", "perception=agents", "frame=egocentric",
              "dynamics=polar_vel,cart_vel", "seeds=1"]  # fmt: skip


def test_a_tiny_study_grid_through_a_slurm_cluster_skips_finished_runs(slurm, tmp_path):
    """crowdexp run backend=slurm: two SLURM jobs of Dask workers train the grid's two runs, each
    once, into the study's run directories; the jobs end with the command; a rerun submits
    nothing and trains nothing."""
    pytest.importorskip("dask_jobqueue", reason="the slurm extra")
    args = ["run", "experiment=all_scenarios", *SMALL_GRID, *STUDY_TINY, f"out_root={tmp_path}",
            "hparams=reference", "backend=slurm", "n_jobs=2", "slurm_memory=1GB",
            "slurm_walltime=00:10:00", "progress=false"]  # fmt: skip
    r = crowdexp(*args, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "0 finished already, 2 to run (slurm)" in r.stdout and "2 job(s)" in r.stdout
    study = tmp_path / "all_scenarios"
    runs = summaries(study)
    assert [str(p.relative_to(study)) for p in runs] == [  # none lost, none twice
        f"all/circle6/agents/{d}/egocentric/seed0" for d in ("cart_vel", "polar_vel")
    ]
    for run in runs:  # trained once: one row per iteration in its metrics
        assert len((run / "metrics.csv").read_text().strip().splitlines()) == 2
    assert len(list((study / "slurm-logs").glob("*.err"))) == 2  # the two jobs' logs
    slurm.wait_idle(60)  # the command cancelled its jobs
    stamps = {p: (p / "summary.json").stat().st_mtime_ns for p in runs}
    r = crowdexp(*args, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "2 finished already, 0 to run" in r.stdout and "job(s)" not in r.stdout
    assert {p: (p / "summary.json").stat().st_mtime_ns for p in runs} == stamps
    with (study / "runs.csv").open() as f:
        assert sorted(row["dynamics"] for row in csv.DictReader(f)) == ["cart_vel", "polar_vel"]


def _trials(storage_url: str, sweep_dir: Path) -> dict[str, list]:
    import optuna

    from crowdexp.experiments.sweep import open_storage

    storage = open_storage(storage_url, sweep_dir)
    return {s.study_name: optuna.load_study(study_name=s.study_name, storage=storage).trials
            for s in optuna.get_all_study_summaries(storage)}  # fmt: skip


def _wait(slurm, job: str, timeout: float) -> None:
    end = time.time() + timeout
    while any(j.split("_")[0] == job for j in slurm.jobs()):
        assert time.time() < end, f"job {job} still queued after {timeout} s"
        time.sleep(0.5)


def test_two_sweep_workers_as_a_job_array_share_one_postgres_study(slurm, postgres_url, tmp_path):
    """crowdexp sweep slurm_array=2: one job array of two workers, each one process, on one
    PostgreSQL study with the median pruner: the cap of trials, each trial once, both workers
    at work; export_only writes the tables from the shared storage."""
    from optuna.trial import TrialState

    d = tmp_path / "sweep"
    args = ["sweep", "pairs=polar_vel:egocentric", "trials=4", f"dir={d}",
            f"storage={postgres_url}", "name=arr", "pruner=median", "pruner.n_startup_trials=1",
            "slurm_array=2", "slurm_memory=1G", "slurm_time=00:10:00", *STUDY_TINY,
            "ppo.iterations=3"]  # fmt: skip
    r = crowdexp(*args, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    job = r.stdout.split("submitted job array ")[1].split()[0]
    script = (d / "slurm" / "sweep.sbatch").read_text()
    assert "#SBATCH --array=0-1" in script and "slurm_array" not in script.split("exec", 1)[1]
    _wait(slurm, job, 240)
    logs = sorted((d / "slurm").glob(f"{job}_*.out"))
    assert [p.name for p in logs] == [f"{job}_0.out", f"{job}_1.out"]
    ((name, trials),) = _trials(postgres_url, d).items()
    assert name == "arr/polar_vel-egocentric"
    done = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(done) == 4, [(t.number, t.state, t.user_attrs.get("fail_kind")) for t in trials]
    assert len({t.user_attrs["run_dir"] for t in done}) == 4  # each trial its own run, once
    assert {t.user_attrs["worker"] for t in done} <= {"0", "1"}
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    assert all("error" not in p.read_text().lower() for p in logs), logs[0].read_text()
    r = crowdexp("sweep", *args[1:6], "export_only=true", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    with (d / "trials.csv").open() as f:
        assert (
            len([row for row in csv.DictReader(f) if row["state"] in ("COMPLETE", "PRUNED")]) == 4
        )


def _rows(metrics: Path) -> list[str]:
    try:
        return metrics.read_text().splitlines()[1:]
    except FileNotFoundError:
        return []


def test_a_train_job_killed_with_scancel_resumes_when_resubmitted(slurm, tmp_path):
    """sbatch of crowdexp train ... resume=true, scancel once it has checkpoints, the same
    sbatch again: the run continues from its checkpoint (its first iterations' rows, with their
    wall times, are those of the first job) and ends with each iteration once."""
    run = tmp_path / "run"
    iterations = 150
    train = [sys.executable, "-m", "crowdexp.cli", "train", *TINY, f"ppo.iterations={iterations}",
             "checkpoint_every=5", f"run_dir={run}", "resume=true"]  # fmt: skip
    env = {**slurm.env(), "PYTHONPATH": str(SRC)}

    def sbatch(log: str) -> str:
        r = subprocess.run([slurm.bindir["sbatch"], "--parsable", "-c", "1", "--mem=1G", "-t", "10",
                            "-o", str(tmp_path / log), "--wrap", "exec " + " ".join(train)],
                           capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        return r.stdout.strip().split(";")[0]

    job = sbatch("first.log")
    end = time.time() + 120
    while len(_rows(run / "metrics.csv")) < 30:
        assert time.time() < end and job in slurm.jobs(), (tmp_path / "first.log").read_text()
        time.sleep(0.2)
    slurm.run("scancel", job)
    _wait(slurm, job, 60)
    assert not (run / "summary.json").exists()
    killed = _rows(run / "metrics.csv")
    assert 30 <= len(killed) < iterations
    job = sbatch("second.log")
    _wait(slurm, job, 240)
    assert (run / "summary.json").exists(), (tmp_path / "second.log").read_text()[-2000:]
    rows = _rows(run / "metrics.csv")
    assert [int(r.split(",")[0]) for r in rows] == list(range(iterations))  # each once
    kept = len(killed) - len(killed) % 5  # up to the last checkpoint: the first job's rows
    assert rows[: kept - 5] == killed[: kept - 5]
