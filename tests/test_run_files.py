"""Run files and run directories: where a run may write, what a resume checks, and the checked
reader of each run file (config, metrics, summary, checkpoint, trajectory).

- A run writes only into a new or empty directory or into its own run directory; nothing is
  written before every check passes; Hydra's directories are checked too (empty, escaping).
- Resume checks the identity stored in the checkpoint (fingerprint, seed, config), not
  ``config.yaml`` alone.
- Reader fuzz: each run file is damaged in several ways (empty, truncated, a garbage row, wrong
  types, NaN) and every command that reads it (train resume=true, evaluate, render, figures)
  gives exit 0 with a sane result or exit 2 with one line naming the file; never a traceback.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from crowdexp.cli import main

TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file() or p.is_dir()}  # fmt: skip


def one_line_error(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("note:")]
    assert len(lines) == 1 and lines[0].startswith("error:"), err[-800:]
    assert "Traceback" not in err and "unexpected" not in err, err[-800:]
    return lines[0]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("trained") / "run"
    assert main(["train", *TINY, f"run_dir={run}"]) == 0
    return run


@pytest.fixture
def run(trained_run, tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("CROWDEXP_TRACEBACK", raising=False)
    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    return copy


# ------------------------------------------------------------------ where a run may write
def test_a_folder_of_user_files_is_never_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "metrics.csv").write_text("my,own\n1,2\n")
    (tmp_path / "notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    for extra in (["hydra.run.dir=."], ["run_dir=.", "overwrite=true"]):
        assert main(["train", *TINY, *extra]) == 2
        line = one_line_error(capsys.readouterr().err)
        assert "no config.yaml" in line and "allowed" in line, line
    (tmp_path / "metrics.csv").unlink()
    before = snapshot(tmp_path)
    assert main(["train", *TINY, "run_dir=."]) == 2
    assert "not a run directory" in one_line_error(capsys.readouterr().err)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "extra, words",
    [
        (["hydra.run.dir="], ["hydra.run.dir", "empty"]),
        (
            ["-m", "seed=0,1", "hydra.sweep.dir=sw", "hydra.sweep.subdir=../../x"],
            ["hydra.sweep.subdir", "leaves"],
        ),
        (
            ["-m", "seed=0,1", "hydra.sweep.dir=sw", "hydra.sweep.subdir=/tmp/x${hydra.job.num}"],
            ["hydra.sweep.subdir", "leaves"],
        ),
        (["run_dir=/sys/kernel"], ["run_dir", "system directory"]),
        (["run_dir=" + "a" * 300], ["run_dir", "300 characters"]),
        (["out_root=" + "/".join(["b" * 200] * 25)], ["out_root", "too long"]),
    ],
)
def test_hydra_and_run_directories_are_checked_before_anything_is_written(
    extra, words, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path.parent)
    assert main(["train", *TINY, *extra]) == 2
    line = one_line_error(capsys.readouterr().err)
    for w in words:
        assert w in line, line
    assert snapshot(tmp_path.parent) == before


def test_a_symlink_loop_and_a_lock_directory_are_one_line(run, tmp_path, capsys):
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    assert main(["train", *TINY, f"run_dir={tmp_path / 'loop' / 'x'}"]) == 2
    assert "run_dir" in one_line_error(capsys.readouterr().err)
    (run / ".lock").mkdir()
    assert main(["train", *TINY, f"run_dir={run}", "resume=true"]) == 2
    assert ".lock is not a lock file" in one_line_error(capsys.readouterr().err)
    assert main(["evaluate", str(run), "trajectory=true", "episodes=1"]) == 2
    assert ".lock" in one_line_error(capsys.readouterr().err)


def test_a_multirun_checks_every_job_before_it_creates_any(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sw").mkdir()
    taken = tmp_path / "sw" / "circle6"  # the second job's directory is a user's file
    taken.write_text("mine")
    before = snapshot(tmp_path)
    assert main(["train", *TINY, "-m", "seed=0,1", "hydra.sweep.dir=sw"]) == 2
    one_line_error(capsys.readouterr().err)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "argv",
    [["seeds=3", "--cfg", "job"], ["-m", "seed=0,1", "--cfg", "job"], ["seeds=3", "--help"]],
)  # fmt: skip
def test_cfg_and_help_with_a_multirun(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", *argv]) == 0
    out = capsys.readouterr().out
    if "--cfg" in argv and "job" in argv:
        jobs = 3 if "seeds=3" in argv else 2
        assert out.count("# job ") == jobs and out.count("ppo:") == jobs, out[:400]
        assert "seed: 1" in out
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------- resume
def test_resume_checks_the_identity_stored_in_the_checkpoint(run, capsys):
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["identity"]["config"]["dynamics.kind"] == "polar_vel"
    # config.yaml edited to say another lr: it matches the command line, the checkpoint does not
    text = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(text.replace("lr: 8.75e-05", "lr: 0.001", 1))
    assert "lr: 0.001" in (run / "config.yaml").read_text()
    before = snapshot(run)
    assert main(["train", *TINY, "ppo.iterations=3", "ppo.lr=1e-3", f"run_dir={run}",
                 "resume=true"]) == 2  # fmt: skip
    line = one_line_error(capsys.readouterr().err)
    assert "ppo.lr=0.001 (trained: 8.75e-05)" in line and "checkpoint.pt" in line, line
    assert snapshot(run) == before


@pytest.mark.parametrize("command", [["evaluate", "episodes=1"], ["render", "rebuild=true"]])
def test_a_checkpoint_of_another_run_is_refused_by_its_readers(command, run, capsys):
    """evaluate and render check checkpoint.pt against config.yaml by the identity stored in the
    checkpoint, as resume does: a config.yaml edited after training is one line naming both
    files, and nothing is written."""
    text = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(text.replace("lr: 8.75e-05", "lr: 0.001", 1))
    before = snapshot(run)
    assert main([command[0], str(run), *command[1:]]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "disagree" in line and "config.yaml" in line and "checkpoint.pt" in line, line
    assert "ppo.lr=0.001 (trained: 8.75e-05)" in line, line
    assert snapshot(run) == before
    (run / "config.yaml").write_text(text)  # the files belong together again: it evaluates
    assert main(["evaluate", str(run), "episodes=1"]) == 0


def test_resume_without_config_yaml_is_refused(run, capsys):
    (run / "config.yaml").unlink()
    before = snapshot(run)
    for extra in ([], ["dynamics=cart_vel"], ["ppo.lr=1e-3"], ["overwrite=true"]):
        assert main(["train", *TINY, "ppo.iterations=3", f"run_dir={run}", "resume=true",
                     *extra]) == 2  # fmt: skip
        line = one_line_error(capsys.readouterr().err)
        assert "no config.yaml" in line, line
    assert snapshot(run) == before


def test_an_old_checkpoint_without_identity_still_resumes(run, capsys):
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    del ckpt["identity"]
    torch.save(ckpt, run / "checkpoint.pt")
    (run / "summary.json").unlink()
    assert main(["train", *TINY, "ppo.iterations=3", f"run_dir={run}", "resume=true"]) == 0
    capsys.readouterr()
    resumed = torch.load(run / "checkpoint.pt", weights_only=True)
    assert resumed["iteration"] == 3 and "identity" in resumed  # stored from now on
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]


def test_a_garbage_row_appended_to_metrics_is_dropped_on_resume(run, capsys):
    with (run / "metrics.csv").open("a") as f:
        f.write("garbage,row\n")
    (run / "summary.json").unlink()
    assert main(["train", *TINY, "ppo.iterations=3", f"run_dir={run}", "resume=true"]) == 0
    assert "dropped its damaged last row" in capsys.readouterr().err
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]


# ---------------------------------------------------------------------------- reader fuzz
def _text(name, fn):
    def damage(run: Path):
        path = run / name
        path.write_text(fn(path.read_text()))

    return damage


def _bytes(name, fn):
    def damage(run: Path):
        path = run / name
        path.write_bytes(fn(path.read_bytes()))

    return damage


def _metrics_cell(column: str, value: str, row: int = 0):
    def fn(text: str) -> str:
        lines = text.splitlines()
        header = lines[0].split(",")
        cells = lines[1 + row].split(",")
        cells[header.index(column)] = value
        lines[1 + row] = ",".join(cells)
        return "\n".join(lines) + "\n"

    return fn


def _summary(edit):
    def fn(text: str) -> str:
        value = json.loads(text)
        edit(value)
        return json.dumps(value)

    return fn


def _checkpoint(edit):
    def damage(run: Path):
        ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
        edit(ckpt)
        torch.save(ckpt, run / "checkpoint.pt")

    return damage


def _nan_weight(ckpt):
    name = next(iter(ckpt["model"]))
    ckpt["model"][name] = torch.full_like(ckpt["model"][name], float("nan"))


def _trajectory(edit):
    def damage(run: Path):
        with np.load(run / "trajectory.npz") as data:
            arrays = {k: data[k] for k in data.files}
        edit(arrays)
        np.savez(run / "trajectory.npz", **arrays)

    return damage


def _set(d, key, value):
    d[key] = value


half = lambda b: b[: len(b) // 2]  # noqa: E731
DAMAGE = {
    "config.yaml": {
        "empty": _text("config.yaml", lambda t: ""),
        "truncated": _text("config.yaml", lambda t: t[: len(t) // 2]),
        "garbage": _text("config.yaml", lambda t: t + "\n: : [ {\n"),
        "types": _text("config.yaml", lambda t: t.replace("seed: 0", "seed: abc", 1)),
        "nan": _text("config.yaml", lambda t: t.replace("lr: 8.75e-05", "lr: .nan", 1)),
    },
    "metrics.csv": {
        "empty": _text("metrics.csv", lambda t: ""),
        "truncated": _bytes("metrics.csv", lambda b: b[: int(len(b) * 0.6)]),
        "garbage": _text("metrics.csv", lambda t: t.replace("\n", "\nzz,\x01,garbage\n", 1)),
        "types": _text("metrics.csv", _metrics_cell("reward", "abc", row=0)),
        "nan": _text("metrics.csv", _metrics_cell("iteration", "nan", row=0)),
    },
    "summary.json": {
        "empty": _text("summary.json", lambda t: ""),
        "truncated": _bytes("summary.json", half),
        "garbage": _text("summary.json", lambda t: t + "}garbage"),
        "types": _text("summary.json", _summary(lambda v: _set(v, "iterations", "two"))),
        "nan": _text("summary.json", lambda t: t.replace('"reward": ', '"reward": NaN, "x": ', 1)),
    },
    "checkpoint.pt": {
        "empty": _bytes("checkpoint.pt", lambda b: b""),
        "truncated": _bytes("checkpoint.pt", half),
        "garbage": _bytes("checkpoint.pt", lambda b: b[:100] + b"\x00garbage" * 50 + b[500:]),
        "types": _checkpoint(lambda c: _set(c, "iteration", "two")),
        "nan": _checkpoint(_nan_weight),
    },
    "trajectory.npz": {
        "empty": _bytes("trajectory.npz", lambda b: b""),
        "truncated": _bytes("trajectory.npz", half),
        "garbage": _bytes("trajectory.npz", lambda b: b"PK\x03\x04" + b"\x00garbage" * 40),
        "types": _trajectory(lambda a: _set(a, "pos", np.array(["a", "b"]))),
        "nan": _trajectory(lambda a: _set(a, "pos", np.full_like(a["pos"], np.nan))),
    },
}
READERS = {  # which commands read each file
    "config.yaml": ("resume", "evaluate", "render", "figures"),
    "metrics.csv": ("resume", "figures"),
    "summary.json": ("resume", "figures"),
    "checkpoint.pt": ("resume", "evaluate", "render"),
    "trajectory.npz": ("render",),
}


def _command(name: str, run: Path, tmp_path: Path) -> list[str]:
    return {
        "resume": ["train", *TINY, "ppo.iterations=2", f"run_dir={run}", "resume=true"],
        "evaluate": ["evaluate", str(run), "episodes=1"],
        "render": ["render", str(run), "stride=50"],
        "figures": [
            "figures",
            f"roots=[{run}]",
            f"out={tmp_path / 'fig'}",
            f"tables={tmp_path / 'tab'}",
        ],  # fmt: skip
    }[name]


CASES = [
    pytest.param(f, how, cmd, id=f"{cmd}-{f}-{how}")
    for f, commands in READERS.items()
    for cmd in commands
    for how in DAMAGE[f]
]


@pytest.mark.parametrize("file, how, command", CASES)
def test_a_damaged_run_file_is_one_line_naming_it(file, how, command, run, tmp_path, capsys,
                                                  monkeypatch):  # fmt: skip
    if command == "render" and file != "trajectory.npz":
        (run / "trajectory.npz").unlink()  # render reads the checkpoint to record one
    if command == "figures":  # figures only: no pictures, the tables are what reads the files
        import crowdexp.commands.figures as figures_command

        monkeypatch.setattr(figures_command, "make_figures", _tables_only)
    DAMAGE[file][how](run)
    code = main(_command(command, run, tmp_path))
    out, err = capsys.readouterr()
    assert code in (0, 2), (code, err[-600:])
    if code == 2:
        line = one_line_error(err)
        assert file in line, line
    else:
        assert "Traceback" not in err and "unexpected" not in err, err[-600:]
        assert (file, how) in SANE, f"{command} accepted a damaged {file} ({how}): {out[-300:]}"


# damage after which a command can still give a sane result: a resumed run drops a torn or
# garbage last row of metrics.csv (it retrains from the checkpoint's iteration), an empty
# metrics.csv is a run without iterations, and a finished run's resume does not need metrics
SANE = {("metrics.csv", "empty"), ("metrics.csv", "truncated")}


def _tables_only(runs, curves, out, value="mean_action", where=""):
    """``make_figures`` drawing nothing: the command has read the run files into its tables."""
    return {}


# ------------------------------------------------------------------------- optuna journal
JOURNAL_DAMAGE = {
    "empty": lambda b: b"",
    "truncated": lambda b: b[: len(b) // 2],
    "garbage": lambda b: b.replace(b"\n", b"\nzz garbage {\n", 1),
    "types": lambda b: b + b'{"op_code": 0, "study_name": 5}\n',
    "nan": lambda b: b + b'{"op_code": NaN, "worker_id": "x"}\n',
    "unknown": lambda b: b + b'{"op_code": "x"}\n',
}


@pytest.fixture(scope="module")
def journal(tmp_path_factory) -> Path:
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    sweep = tmp_path_factory.mktemp("sweep")
    storage = JournalStorage(JournalFileBackend(str(sweep / "journal.log")))
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="default/polar_vel-egocentric", storage=storage)
    study.optimize(lambda t: t.suggest_float("lr", 1e-5, 1e-2), n_trials=3)
    return sweep / "journal.log"


@pytest.mark.parametrize("how", list(JOURNAL_DAMAGE))
def test_a_damaged_journal_is_one_line_or_set_aside(how, journal, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "journal.log").write_bytes(JOURNAL_DAMAGE[how](journal.read_bytes()))
    code = main(["sweep", "pairs=polar_vel:egocentric", "export_only=true", f"dir={sweep}"])
    err = capsys.readouterr().err
    assert code in (0, 2), err[-600:]
    if code == 2:
        assert "journal.log" in one_line_error(err)
    else:  # a torn record is set aside with a note, the complete ones are kept
        assert "Traceback" not in err and "unexpected" not in err, err[-600:]
        assert how in ("empty", "truncated", "garbage", "nan"), (how, err[-300:])


def test_an_interrupted_extension_is_not_tabled_as_finished(run):
    """The run files are checked against each other: an extension of a finished run
    (resume=true, a larger ppo.iterations) that stopped before its final evaluation leaves the
    shorter run's summary.json behind; it is not that run's final evaluation."""
    import yaml

    from crowdexp.analysis.runs.table import collect, final_table

    (done,) = final_table(collect([run.parent])).to_dict("records")
    assert done["finished"] and done["iterations"] == 2 and np.isfinite(done["mean_action.reward"])
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    cfg["ppo"]["iterations"] = 4  # what train writes when the extension starts
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    lines = (run / "metrics.csv").read_text().splitlines()
    last = lines[-1].split(",")
    last[0] = "2"  # the extension's first iteration, logged before the interruption
    (run / "metrics.csv").write_text("\n".join([*lines, ",".join(last)]) + "\n")
    (row,) = final_table(collect([run.parent])).to_dict("records")
    assert not row["finished"] and row["iterations"] == 3
    assert np.isnan(row["mean_action.reward"]) and np.isnan(row["train_cpu_s"])
    cfg["ppo"]["iterations"] = 3  # planned 3, logged 3, but the summary evaluated 2
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert not final_table(collect([run.parent])).iloc[0]["finished"]
