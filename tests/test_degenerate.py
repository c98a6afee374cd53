"""Degenerate but allowed input gets a refusal or its caveat, not a silent meaningless result:
a sweep storage that does not persist (an in-memory SQLite database: every worker process would
see its own), a URL of no database, and a training budget with no final evaluation
(``eval_episodes=0``). The fit of too few distinct points is ``tests/test_validation.py``'s."""

from __future__ import annotations

import json

import pytest

from crowdexp.cli import main

TINY = ["ppo.iterations=1", "max_steps=5", "scenario=circle6", "ppo.num_envs=1",
        "progress=false"]  # fmt: skip


@pytest.mark.parametrize("storage, words", [
    ("sqlite:///:memory:", ["in-memory database", "does not persist"]),
    ("sqlite://", ["in-memory database"]),
    ("sqlite:///file::memory:?cache=shared", ["in-memory database"]),
    ("bogus://x", ["'bogus' is not a database", "postgresql://"]),
])  # fmt: skip
def test_a_sweep_storage_that_does_not_persist_is_refused(storage, words, tmp_path, capsys,
                                                          monkeypatch):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", f"storage={storage}", "trials=1", *TINY]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and all(w in err for w in words), err
    assert "allowed:" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "url",
    [
        "sqlite:///sweep.db",
        "sqlite:////abs/sweep.db",
        "postgresql://user@host/db",
        "mysql://user@host/db",
    ],
)
def test_a_database_that_persists_is_a_storage(url):
    """The control: a file or a server passes the same check."""
    from crowdexp.experiments.sweep.storage import check_persists

    check_persists(url)


def test_a_run_without_a_final_evaluation_says_so(tmp_path, capsys):
    argv = ["train", "eval_episodes=0", f"out_root={tmp_path}", *TINY]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "note: eval_episodes=0" in out and "no final evaluation" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["sampled"] == {}
