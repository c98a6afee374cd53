"""``make figures`` rebuilds the committed results byte for byte, from the committed tables alone.

The Makefile and the committed files under ``results/`` are copied into a temporary directory
(what a clean clone holds there), ``make -C <copy> figures`` runs with this checkout's code, and
then every file in the copy must be committed and hold the committed bytes: a figure that
comes out different, or a file written that is not committed, fails. Every committed file that
``make figures`` does not rewrite must be one of its inputs (:data:`INPUTS`), so a new committed
figure that it cannot rebuild fails too (list it, with its command, in the Makefile's comment
above ``figures:`` and here).

A failure after a library upgrade (matplotlib, seaborn, Pillow, pandas, torch) that moved some
pixels is fixed by running ``make figures`` and committing the files it changed.
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the committed files under results/ that make figures reads but does not write (the Makefile's
# comment above `figures:` names the command that makes each)
INPUTS = (
    "results/bench/*",
    "results/train/*",
    "results/validation/*.csv",
    "results/validation/ring/*.csv",
    "results/figures/*_trajectory.png",
    "results/study_*/final.csv",
    "results/study_*/curves.parquet",
    "results/sweep_demo*/*.csv",
    "results/sweep_circle12_r4/trials.csv",
    "results/sweep_circle12_r4/*.parquet",
    "results/sweep_circle12_r4/*.json",
    "results/policies/*/*",
    "results/study_*/policies/*/*",
)
OLD = 1_000_000_000  # the copies' modification time (2001): a file make figures writes is newer


def committed(paths: tuple[str, ...]) -> list[str]:
    """The files of ``paths`` that git tracks in this checkout (skip without git)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--", *paths], cwd=ROOT,
                             capture_output=True, check=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"no git checkout to read the committed files from ({e})")
    return [p for p in out.decode().split("\0") if p and (ROOT / p).is_file()]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_make_figures_rebuilds_the_committed_results_byte_for_byte(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("no make")
    files = committed(("Makefile", "results"))
    assert "Makefile" in files and any(f.startswith("results/") for f in files)
    repo = tmp_path / "repo"
    for f in files:
        (repo / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROOT / f, repo / f)
        os.utime(repo / f, (OLD, OLD))
    # BIN/crowdexp: this interpreter with this checkout's code, whatever is installed
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "crowdexp").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m crowdexp.cli "$@"\n')
    (bin_dir / "crowdexp").chmod(0o755)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT / "src"), os.environ.get("PYTHONPATH")) if p)}  # fmt: skip
    env.pop("MAKEFLAGS", None)  # a make running this test passes its own flags on
    r = subprocess.run(["make", "-C", str(repo), "figures", f"BIN={bin_dir}"], env=env,
                       capture_output=True, text=True, timeout=840)  # fmt: skip
    assert r.returncode == 0, f"make figures failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"

    written = sorted(str(p.relative_to(repo)) for p in repo.rglob("*") if p.is_file())
    untracked = [f for f in written if f not in files]
    changed = [f for f in files if (repo / f).read_bytes() != (ROOT / f).read_bytes()]
    missing = [f for f in files if not (repo / f).is_file()]
    kept = [f for f in files if (repo / f).is_file() and (repo / f).stat().st_mtime == OLD]
    not_rebuilt = [f for f in kept if f != "Makefile" and not any(fnmatch.fnmatch(f, g)
                   for g in INPUTS)]  # fmt: skip
    assert not untracked, f"make figures wrote files that are not committed: {untracked}"
    assert not missing, f"make figures removed committed files: {missing}"
    assert not changed, (
        f"make figures changed {len(changed)} committed file(s): {changed} (run make figures "
        "and commit them, if the change is meant)"
    )
    assert not not_rebuilt, (
        f"committed files that make figures neither rebuilds nor reads: {not_rebuilt} "
        "(make figures should draw them, or they are inputs: INPUTS and the Makefile comment)"
    )
    rebuilt = set(files) - set(kept)
    for must in (
        "results/figures/scenarios.png",
        "results/study_circle12/figures/findings.md",
        "results/validation/fd.png",
        "results/validation/ring/fd.png",
        "results/sweep_demo_small/figures/summary.md",
    ):
        assert must in rebuilt, f"make figures did not rewrite {must}"  # fmt: skip
