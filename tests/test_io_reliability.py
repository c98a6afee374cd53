"""Issue 42, I/O: every write goes through crowdexp.fileio (temporary file + rename, one-line
errors naming the path), a closed stdout never kills a command or a training, and every command
that writes into a run directory holds the run's lock."""

from __future__ import annotations

import ast
import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from crowdexp import fileio
from crowdexp.cli import main
from crowdexp.compose import compose_run
from crowdexp.errors import WriteFailed
from crowdexp.runs.lock import LOCK_NAME, RunLock
from crowdexp.runs.train import train

TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip
ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "crowdexp"
LISTED = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EISDIR,
          errno.ENOTDIR, errno.ENAMETOOLONG)  # fmt: skip


def _no_temporaries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if ".tmp" in p.name)


def _one_line(e: BaseException) -> str:
    text = str(e)
    assert "\n" not in text and text, text
    return text


# ------------------------------------------------------------------------------ the helper
class _FullDisk:
    """A file whose writes put half of what they are given, then fail with ``code``."""

    def __init__(self, f, code: int):
        self.f, self.code = f, code

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        raise OSError(self.code, os.strerror(self.code))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    target.write_text('{"old": true}\n')
    real_open = open

    def full_disk_open(*args, **kwargs):
        return _FullDisk(real_open(*args, **kwargs), errno.ENOSPC)

    monkeypatch.setattr(fileio, "open", full_disk_open, raising=False)
    with pytest.raises(WriteFailed) as info:
        fileio.write_json(target, {"new": list(range(1000))})
    text = _one_line(info.value)
    assert text.startswith(f"no space left on device writing {target}"), text
    assert target.read_text() == '{"old": true}\n'
    assert sorted(tmp_path.iterdir()) == [target]


@pytest.mark.parametrize("code", LISTED)
def test_each_listed_errno_is_one_line_naming_the_path(tmp_path, monkeypatch, code):
    target = tmp_path / "checkpoint.pt"
    fileio.save_torch(target, {"iteration": 1})
    before = target.read_bytes()
    real_open = open
    monkeypatch.setattr(fileio, "open", lambda *a, **k: _FullDisk(real_open(*a, **k), code),
                        raising=False)  # fmt: skip
    with pytest.raises(WriteFailed) as info:
        fileio.save_torch(target, {"iteration": 2, "weights": torch.zeros(1000)})
    text = _one_line(info.value)
    assert text.startswith(f"{fileio.WHAT[code]} writing {target}"), text
    assert target.read_bytes() == before and sorted(tmp_path.iterdir()) == [target]


def test_the_table_names_every_listed_errno_in_its_own_words():
    assert set(LISTED) <= set(fileio.WHAT)
    assert len({fileio.WHAT[c] for c in LISTED}) == len(LISTED)


def test_a_directory_where_the_file_should_be(tmp_path):
    target = tmp_path / "trajectory.npz"
    (target / "inside").mkdir(parents=True)
    with pytest.raises(WriteFailed) as info:
        fileio.save_npz(target, {"pos": np.zeros((2, 1, 2))})
    text = _one_line(info.value)
    assert text.startswith(f"a directory is in the way writing {target}"), text
    assert (target / "inside").is_dir() and _no_temporaries(tmp_path) == []


def test_a_file_where_a_folder_should_be(tmp_path):
    (tmp_path / "figures").write_text("not a folder")
    with pytest.raises(WriteFailed) as info:
        fileio.write_text(tmp_path / "figures" / "a.csv", "x\n")
    text = _one_line(info.value)
    assert str(tmp_path / "figures") in text and "a.csv" in text, text
    assert (tmp_path / "figures").read_text() == "not a folder"


def test_an_interrupt_mid_write_removes_the_temporary(tmp_path):
    target = tmp_path / "a.csv"
    target.write_text("old\n")
    with pytest.raises(KeyboardInterrupt), fileio.atomic_open(target) as f:
        f.write("new, half")
        raise KeyboardInterrupt
    assert target.read_text() == "old\n" and sorted(tmp_path.iterdir()) == [target]


def test_a_failed_append_is_cut_back_and_is_one_line(tmp_path):
    log = tmp_path / "metrics.csv"
    log.write_text("iteration,reward\n0,1.5\n")
    with pytest.raises(WriteFailed) as info, fileio.appending(log) as f:
        f.write("1,2.")
        f.flush()
        raise OSError(errno.ENOSPC, "No space left on device")
    assert _one_line(info.value).startswith(f"no space left on device appending to {log}")
    assert log.read_text() == "iteration,reward\n0,1.5\n"


# ----------------------------------------------------------------------- training, end to end
def test_a_full_disk_at_checkpoint_time_is_one_line_and_leaves_no_partial_file(
    tmp_path, monkeypatch, capsys
):
    calls = []
    real_open = open

    def full_disk_for_checkpoints(file, *args, **kwargs):
        f = real_open(file, *args, **kwargs)
        if "checkpoint.pt" not in str(file):
            return f
        calls.append(file)
        return _FullDisk(f, errno.ENOSPC)

    monkeypatch.setattr(fileio, "open", full_disk_for_checkpoints, raising=False)
    run = tmp_path / "run"
    capsys.readouterr()
    assert main(["train", f"run_dir={run}", *TINY]) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert calls and len(lines) == 1, err
    assert lines[0].startswith("error: no space left on device writing "), err
    assert str(run / "checkpoint.pt") in lines[0] and "Traceback" not in err
    assert _no_temporaries(run) == [] and not (run / "checkpoint.pt").exists()
    assert not (run / LOCK_NAME).exists()


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs (root only; skipped where it cannot be mounted)."""
    where = tmp_path / "small"
    where.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)],
                       capture_output=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"no tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


def test_a_real_full_disk_is_one_line_and_leaves_no_partial_file(small_disk, tmp_path):
    """The same with the kernel's ENOSPC (torch.save into a file reports it as a RuntimeError
    of its C++ stream, so the checkpoint is serialised in memory first)."""
    run = small_disk / "run"
    proc = _cli("train", f"run_dir={run}", *TINY, cwd=tmp_path)
    out, err = (s.decode() for s in proc.communicate(timeout=300))
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 1 and len(lines) == 1, err
    assert lines[0].startswith("error: no space left on device writing "), err
    assert "Traceback" not in err and _no_temporaries(run) == []
    assert not (run / LOCK_NAME).exists()


def test_a_real_full_disk_before_hydra_writes_its_files_is_one_line(small_disk, tmp_path):
    """Hydra writes ``.hydra/*.yaml`` itself, before the task: on a disk with no space left
    that is one line naming the folder, and no half-written YAML is left."""
    subprocess.run(["dd", "if=/dev/zero", f"of={small_disk / 'fill'}", "bs=1k", "count=64"],
                   capture_output=True)  # fmt: skip
    run = small_disk / "run"
    proc = _cli("train", f"run_dir={run}", *TINY, cwd=tmp_path)
    out, err = (s.decode() for s in proc.communicate(timeout=300))
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 1 and len(lines) == 1, err
    assert lines[0].startswith(f"error: no space left on device writing {run / '.hydra'}"), err
    assert "Traceback" not in err and list(run.rglob("*.yaml")) == []


# Hydra's own writes of .hydra/*.yaml (builtins.open inside Hydra) put half and fail: ENOSPC
HYDRA_FULL_DISK = """
import builtins, errno

_open = builtins.open


class _Half:
    def __init__(self, f):
        self.f = f

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        raise OSError(errno.ENOSPC, "No space left on device")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def _full(file, mode="r", *args, **kwargs):
    f = _open(file, mode, *args, **kwargs)
    return _Half(f) if "/.hydra/" in str(file) and "w" in mode else f


builtins.open = _full
"""

FAIL_SEED_1 = """
import crowdexp.runs.train as _train

_real = _train.train


def _failing(cfg):
    if cfg.seed == 1:
        raise RuntimeError("injected failure of seed 1")
    return _real(cfg)


_train.train = _failing
"""


def _injected(tmp_path, code: str, *args: str) -> subprocess.CompletedProcess:
    inject = tmp_path / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(inject), str(SRC)])}
    for key in ("CROWDEXP_TRACEBACK", "HYDRA_FULL_ERROR"):
        env.pop(key, None)
    return subprocess.run([sys.executable, "-m", "crowdexp.cli", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


@pytest.mark.parametrize("multirun", [False, True])
def test_hydras_own_files_on_a_full_disk_are_one_line_and_no_half_file(tmp_path, multirun):
    run = tmp_path / "run"
    where = ["-m", "seed=0", f"hydra.sweep.dir={run}"] if multirun else [f"run_dir={run}"]
    r = _injected(tmp_path, HYDRA_FULL_DISK, "train", *where, *TINY)
    lines = [line for line in r.stderr.splitlines() if line.strip() and "[HYDRA]" not in line]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: no space left on device writing "), r.stderr
    assert "Hydra's copy of the config was not kept" in lines[0] and "Traceback" not in r.stderr
    assert list(run.rglob("*.yaml")) == [] and not list(run.rglob("checkpoint.pt"))


def test_a_failed_multirun_job_is_one_line_after_hydras_note_of_which(tmp_path):
    sweep = tmp_path / "sweep"
    r = _injected(tmp_path, FAIL_SEED_1, "train", "-m", "seed=0,1", *TINY,
                  f"hydra.sweep.dir={sweep}", "n_jobs=1")  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert lines[-1] == "error: injected failure of seed 1", r.stderr
    assert lines[-2].startswith("Error executing job with overrides: ") and "seed=1" in lines[-2]
    assert [p.parent.name.split("-")[0] for p in sweep.rglob("summary.json")] == ["seed0"]


# ------------------------------------------------------------------------ a closed stdout
def _cli(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("CROWDEXP_TRACEBACK", None)
    return subprocess.Popen([sys.executable, "-m", "crowdexp.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip


def _closed_reader(*args: str, cwd: Path) -> tuple[int, str]:
    """Run the CLI with a stdout pipe whose reader is gone at once (``| head -c 0``)."""
    proc = _cli(*args, cwd=cwd)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    return proc.wait(timeout=300), err


@pytest.fixture
def trained(tmp_path) -> Path:
    run = tmp_path / "run"
    train(compose_run([*TINY, f"run_dir={run}"]))
    return run


def test_evaluate_into_a_closed_pipe_exits_quietly(trained, tmp_path):
    code, err = _closed_reader("evaluate", str(trained), "episodes=1", cwd=tmp_path)
    assert "Traceback" not in err and "BrokenPipe" not in err and "Exception" not in err, err
    assert code == 141, (code, err)


def test_training_with_a_closed_stdout_still_finishes(tmp_path):
    run = tmp_path / "closed"
    args = [f"run_dir={run}", *TINY, "progress=true", "log_every=1"]
    code, err = _closed_reader("train", *args, cwd=tmp_path)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert (run / "summary.json").is_file() and (run / "trajectory.npz").is_file(), err
    assert code == 141, (code, err)


# ---------------------------------------------------------------------------------- locks
def test_evaluate_with_a_trajectory_is_refused_while_the_run_is_locked(trained, tmp_path):
    before = (trained / "trajectory.npz").read_bytes()
    with RunLock(trained, "training"):
        proc = _cli("evaluate", str(trained), "episodes=1", "trajectory=true", cwd=tmp_path)
        out, err = (s.decode() for s in proc.communicate(timeout=300))
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"error: {trained} is locked"), err
    assert out == "" and (trained / "trajectory.npz").read_bytes() == before
    assert _no_temporaries(trained) == []


def test_evaluate_reads_the_checkpoint_under_the_lock(trained, monkeypatch):
    """The lock is held from before the checkpoint is read, so a resume=true extension that
    starts meanwhile is refused instead of having its trajectory.npz replaced by the old
    policy's episode."""
    import crowdexp.runs.evaluate as evaluate

    seen = []
    real = evaluate.load_model

    def load_model(run_dir, cfg, env, **kwargs):
        seen.append((run_dir / LOCK_NAME).is_file())
        return real(run_dir, cfg, env, **kwargs)

    monkeypatch.setattr(evaluate, "load_model", load_model)
    evaluate.evaluate_run(trained, 1, trajectory=True)
    evaluate.evaluate_run(trained, 1, trajectory=False)
    assert seen == [True, False]
    assert not (trained / LOCK_NAME).exists()


# ------------------------------------------------------------------ no write bypasses fileio
WRITE_METHODS = {"write_text", "write_bytes", "to_csv", "to_parquet", "to_json", "to_pickle",
                 "savefig", "savez", "savez_compressed", "savetxt", "save"}  # fmt: skip
RENAMES = {("os", "replace"), ("os", "rename"), ("shutil", "copy"), ("shutil", "copyfile"),
           ("shutil", "copy2"), ("shutil", "move"), ("json", "dump")}  # fmt: skip
# (file under src/crowdexp, what) -> why it may write without crowdexp.fileio
EXEMPT = {
    ("runs/lock.py", "fdopen"): "the lock file is created with O_EXCL and written in place; "
    "a rename over it would race with another writer (errors: fileio.write_error)",
    ("experiments/sweep/campaign.py", "open"): "results.lock, an empty file to flock; no data",
    ("experiments/sweep/journal.py", "open"): "the journal's torn tail is cut in place under "
    "its lock: readers keep byte offsets (errors: fileio.translate)",
    ("analysis/reward_model.py", "savetxt"): "into the file of a fileio.atomic_open",
    ("rl/native/__init__.py", "replace"): "the compiler writes the library into a temporary "
    "folder; the rename makes it atomic (failures fall back to torch)",
}


def _mode(call: ast.Call, position: int) -> str | None:
    for k in call.keywords:
        if k.arg == "mode" and isinstance(k.value, ast.Constant):
            return str(k.value.value)
    if len(call.args) > position and isinstance(call.args[position], ast.Constant):
        return str(call.args[position].value)
    return None


def bypasses(source: str) -> list[tuple[int, str]]:
    """(line, what) of every write in ``source`` that does not go through crowdexp.fileio."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id == "open":
            mode = _mode(node, 1)
            if mode and set(mode) & set("wax+"):
                found.append((node.lineno, "open"))
        elif isinstance(f, ast.Attribute):
            owner = f.value.id if isinstance(f.value, ast.Name) else None
            if f.attr in ("open", "fdopen"):
                mode = _mode(node, 0 if f.attr == "open" and owner != "os" else 1)
                if mode and set(mode) & set("wax+"):
                    found.append((node.lineno, f.attr))
            else:
                saves = f.attr != "save" or owner in ("torch", "np", "numpy", "OmegaConf")
                if (owner, f.attr) in RENAMES or (f.attr in WRITE_METHODS and saves):
                    found.append((node.lineno, f.attr))
    return sorted(found)


def test_the_checker_finds_a_bypass():
    source = (
        "import os, torch\nfrom pathlib import Path\n"
        "open('a', 'w').write('x')\nPath('b').write_text('x')\ntorch.save({}, 'c')\n"
        "df.to_csv('d')\nfig.savefig('e.png')\nos.replace('f', 'g')\nPath('h').open('a')\n"
        "open('i').read()\nwrite_text('j', 'x')\nplan.save()\n"
    )
    assert [what for _, what in bypasses(source)] == [
        "open", "write_text", "save", "to_csv", "savefig", "replace", "open",
    ]  # fmt: skip


def test_no_write_of_the_package_bypasses_fileio():
    found, used = [], set()
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel == "fileio.py":
            continue
        for line, what in bypasses(path.read_text()):
            if (rel, what) in EXEMPT:
                used.add((rel, what))
            else:
                found.append(f"{rel}:{line}: {what}")
    assert found == [], "write through crowdexp.fileio (or add a reasoned EXEMPT entry)"
    assert used == set(EXEMPT), f"stale exemptions: {set(EXEMPT) - used}"


def test_a_directory_written_whole_replaces_the_old_one_or_leaves_it(tmp_path):
    """atomic_directory (shipped policies): the old directory stays as it was when the block
    fails, and is replaced whole when it succeeds; no temporary directory is left either way."""
    target = tmp_path / "out" / "policy"
    with fileio.atomic_directory(target) as d:
        fileio.write_text(d / "a.txt", "first")
    assert (target / "a.txt").read_text() == "first"
    with pytest.raises(RuntimeError), fileio.atomic_directory(target) as d:
        fileio.write_text(d / "a.txt", "second")
        raise RuntimeError("the evaluation failed")
    assert (target / "a.txt").read_text() == "first"
    with fileio.atomic_directory(target) as d:
        fileio.write_text(d / "b.txt", "third")
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in target.parent.iterdir()) == ["policy"]
