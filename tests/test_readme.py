"""Every command line shown in README.md and in the manual (docs/*.md) runs as typed (a tiny
budget appended), and the numbers the text quotes from committed tables are those tables'.

The commands are read from the ``bash`` blocks of README.md and of every page of docs/, so a
documented command that does not work is a failing test here. Each runs in a fresh working
directory through ``crowdexp.cli.main`` (the same entry point as the console script), with the
budget of :data:`TINY` appended as extra overrides (later overrides win). Placeholders stand for
a tiny trained run: ``RUN_DIR``, the ``outputs/runs/.../seed0-*`` glob, and
``outputs/demo/circle6`` where a command reads it; ``...`` in ``crowdexp train ... resume=true``
stands for that run's own overrides.
"""

from __future__ import annotations

import glob
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from crowdexp.cli import main
from crowdexp.config import GROUPS

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
TEXTS = [README, *sorted(DOCS.glob("*.md"))]  # the front page and the manual's pages
TRAIN_TINY = ["ppo.iterations=1", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=10",
              "eval_episodes=1", "ppo.num_envs=1", "progress=false"]  # fmt: skip
TINY = {  # per command (and sub-command): the budget appended to the README's line
    "train": TRAIN_TINY,
    "evaluate": ["episodes=1", "max_steps=10"],
    "validate": [
        "densities=[1]",
        "seeds=1",
        "warmup=1",
        "measure=2",
        "widths=[1.0,1.2]",  # a flow fit needs 2 widths
        "n_agents=10",
    ],
    "bench": [
        "quick=true",
        "scenarios=[circle12]",
        "batches=[1]",
        "perceptions=[agents]",
        "blocks=1",
        "steps=1",
    ],  # fmt: skip
    "analyze": [],
    "sweep": ["trials=1", *TRAIN_TINY],
    "run": [
        "scenario=circle12",
        "perception=agents",
        "dynamics=polar_vel",
        "frame=egocentric",
        "seeds=1",
        "n_jobs=1",
        *TRAIN_TINY,
    ],  # fmt: skip
    "show": [],
    "render": [],
    "figures": [],
    "export": ["episodes=1"],
}
NO_BUDGET = ("--help", "--cfg")  # print and exit: nothing to shorten


def bash_blocks(text: str) -> list[str]:
    return re.findall(r"```bash\n(.*?)```", text, flags=re.S)


def readme_commands() -> list[str]:
    """The ``crowdexp`` and ``make`` lines of the bash blocks of README.md and docs/*.md
    (continuations joined, comments dropped; each command once, in the order shown)."""
    out = []
    for block in (b for path in TEXTS for b in bash_blocks(path.read_text())):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.strip()
            if line.startswith(("crowdexp ", ".venv/bin/crowdexp", "make ")):
                out.append(" ".join(shlex.split(line, comments=True)))
    return list(dict.fromkeys(out))


COMMANDS = [c for c in readme_commands() if not c.startswith("make ")]
SLOW = (" -m ", "seeds=", "validate all")  # process pools and every check: `make test` only
CASES = [pytest.param(c, marks=pytest.mark.slow) if any(s in f"{c} " for s in SLOW) else c
         for c in COMMANDS]  # fmt: skip


def test_the_readme_shows_the_design_command_first_and_every_make_target_exists():
    commands = readme_commands()
    assert "crowdexp train +dynamics=polar_vel" in commands
    front = [c for b in bash_blocks(README.read_text()) for c in b.splitlines()]
    assert any(c.startswith("crowdexp train +dynamics=polar_vel") for c in front)
    assert len(COMMANDS) >= 20
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][a-z-]*):", makefile, flags=re.M))
    for c in commands:
        if c.startswith("make "):
            for target in c.split()[1:]:
                assert target in targets, f"README names `make {target}`, the Makefile has none"


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """A tiny run of the default config (the main job's directory layout)."""
    root = tmp_path_factory.mktemp("readme-run")
    assert main(["train", f"out_root={root}", *TRAIN_TINY]) == 0
    (run,) = root.glob("circle12/agents-egocentric-polar_vel/seed0-*")
    return run


def _my_conf(cwd: Path) -> None:
    """``my_conf/scenario/ring8.yaml`` as the manual's "Extending" page shows it."""
    for block in re.findall(r"```yaml\n(.*?)```", (DOCS / "extending.md").read_text(), flags=re.S):
        if "name: ring8" in block:
            (cwd / "my_conf" / "scenario").mkdir(parents=True)
            (cwd / "my_conf" / "scenario" / "ring8.yaml").write_text(block)
            return
    raise AssertionError("docs/extending.md shows no my_conf/scenario/ring8.yaml")


def _arguments(command: str, cwd: Path, run: Path) -> list[str]:
    """The README's command line as argv, its placeholders resolved in `cwd`."""
    words = command.split()
    words = words[1:] if words[0].endswith("crowdexp") else words
    name = words[0]
    reads_demo = name != "train" and "outputs/demo/circle6" in command
    if "RUN_DIR" in command or "..." in words:
        shutil.copytree(run, cwd / "run")
    if "seed0-*" in command:
        shutil.copytree(run, cwd / "outputs/runs/circle12/agents-egocentric-polar_vel/seed0-x")
    if reads_demo:
        shutil.copytree(run, cwd / "outputs/demo/circle6")
    if "--config-dir" in words:
        _my_conf(cwd)
    for committed in re.findall(r"results/[\w./-]+", command):  # typed at the checkout's root
        src, dst = ROOT / committed, cwd / committed
        if src.is_dir() and not dst.exists():
            shutil.copytree(src, dst)
    args = []
    for w in words[1:]:
        if w == "...":  # the run's own config, extended by one iteration
            args += ["run_dir=run", *TRAIN_TINY, "ppo.iterations=2"]
            continue
        w = w.replace("RUN_DIR", "run")
        matches = sorted(glob.glob(w, root_dir=cwd)) if "*" in w else []
        args += matches or [w]
    budget = [] if any(f in args for f in NO_BUDGET) else TINY[name]
    if name == "train" and "--config-dir" in args:
        budget = [b for b in budget if not b.startswith("ppo.num_envs")]
    return [name, *args, *budget]


@pytest.mark.parametrize("command", CASES)
def test_readme_command_runs_as_typed(command, trained_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = _arguments(command, tmp_path, trained_run)
    if any(a in ("-m", "--multirun") or a.startswith(("seeds=", "n_jobs=")) for a in argv):
        # joblib's worker processes outlive a call and keep the directory they started in:
        # a multirun gets processes of its own, started here, as the console script would
        r = subprocess.run([sys.executable, "-m", "crowdexp.cli", *argv], cwd=tmp_path,
                           capture_output=True, text=True, timeout=600)  # fmt: skip
        code, err = r.returncode, r.stderr
    else:
        try:
            code = main(argv)
        except SystemExit as e:  # --help of Hydra and argparse
            code = e.code or 0
        err = capsys.readouterr().err
    assert code == 0, f"{command!r} ({argv}) exited {code}: {err[-2000:]}"
    if argv[0] == "train" and not set(argv) & {"--help", "--cfg"}:
        summaries = list(tmp_path.rglob("summary.json"))
        assert summaries, f"{command!r} trained nothing"


def test_the_design_command_trains_polar_vel_and_a_refused_one_writes_nothing(tmp_path):
    out = tmp_path / "out"
    assert main(["train", "+dynamics=cart_acc", f"out_root={out}", *TRAIN_TINY]) == 0
    (summary,) = out.rglob("summary.json")
    assert "agents-egocentric-cart_acc" in str(summary)
    config = yaml.safe_load((summary.parent / "config.yaml").read_text())
    assert config["dynamics"]["kind"] == "cart_acc"
    # every group takes the +group=option form
    options = {"scenario": "circle6", "perception": "rays", "frame": "absolute",
               "dynamics": "cart_vel", "reward": "energy", "model": "deepsets",
               "ppo": "reference"}  # fmt: skip
    assert set(options) == set(GROUPS)
    for group, option in options.items():
        assert main(["train", f"+{group}={option}", "--cfg", "job"]) == 0, group
    # refused: nothing on disk
    bad = tmp_path / "bad"
    assert main(["train", "+dynamics=nope", f"run_dir={bad}", *TRAIN_TINY]) == 2
    assert main(["train", "experiment=collision", f"run_dir={bad}", *TRAIN_TINY]) == 2
    assert main(["train", "+dynamics=polar_vel", "ppo.lr=-1", f"run_dir={bad}"]) == 2
    assert not bad.exists()


def test_the_pettingzoo_keywords_the_readme_and_docstring_name_are_the_constructors():
    import inspect

    from crowdexp.pettingzoo import crowd_v0
    from crowdexp.pettingzoo.env import CrowdParallelEnv

    taken = set(inspect.signature(CrowdParallelEnv.__init__).parameters) - {"self"}
    text = " ".join((DOCS / "python.md").read_text().split())
    listed = re.search(r"both pass PettingZoo's API tests\. Keywords: (.*?)\. Observations", text)
    assert listed, "docs/python.md's PettingZoo section lists no keywords"
    assert set(re.findall(r"`(\w+)(?:=[^`]*)?`", listed.group(1))) - {"Scenario"} == taken
    doc = " ".join(crowd_v0.__doc__.split())
    named = re.search(r"\((``scenario``.*?)\)\.", doc)
    assert set(re.findall(r"``(\w+)``", named.group(1))) == taken


def test_the_readme_campaign_progress_is_the_committed_tables():
    """The hand-updated progress line of the circle12 campaign says what the committed table
    holds: the runs committed, and the CPU hours spent and left as `progress` computes them."""
    import pandas as pd

    from crowdexp.analysis.study.tables import progress

    final = pd.read_csv(ROOT / "results" / "study_circle12" / "final.csv")
    text = " ".join((DOCS / "experiments.md").read_text().split())
    said = re.search(
        r"Progress \(updated as runs land\): \*\*(\d+)/(\d+) runs committed\*\*"
        r".*?([\d.]+) CPU hours spent.*?about ([\d.]+) CPU hours left",
        text,
    )
    assert said, "docs/experiments.md has no campaign progress line"
    done, total, spent, left = said.groups()
    assert (int(done), int(total)) == (final["run"].nunique(), 42)
    computed = re.search(r"; ([\d.]+) CPU hours spent, about ([\d.]+) left", progress(final, 42))
    assert float(spent) == float(computed.group(1)), (spent, computed.group(0))
    assert round(float(left)) == round(float(computed.group(2))), (left, computed.group(0))


def _numbers(text: str) -> list[str]:
    return re.findall(r"(?<![\w.#])-?\d+\.\d+(?![\w.])", text)


def test_the_readme_headline_numbers_are_the_linked_tables():
    """Each headline result links to the committed file it comes from, and every decimal it
    quotes is a number of that file (to the digits quoted: 0.072 for 0.07171; SPEC section
    numbers aside)."""
    text = README.read_text().split("## Headline results", 1)[1].split("\n## ", 1)[0]
    bullets = [" ".join(b.split()) for b in re.split(r"\n- ", text) if b.strip()]
    assert 3 <= len(bullets) <= 5, bullets
    for bullet in bullets:
        links = re.findall(r"\]\((results/[^)]+)\)", bullet)
        assert links, f"a headline without a link to its results file: {bullet[:80]}"
        source = " ".join((ROOT / link).read_text() for link in links)
        values = [float(n) for n in _numbers(source)]
        said = re.sub(r"SPEC [\d.]+", "", bullet.split("](results/")[0])  # section numbers
        for quoted in _numbers(said):
            half = 0.5 * 10.0 ** -len(quoted.split(".")[1])
            assert quoted in source or any(abs(v - float(quoted)) <= half + 1e-12
                                           for v in values), (quoted, links)  # fmt: skip


def test_the_readme_python_example_runs():
    (code,) = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert set(scope["obs"]) and scope["reward"].shape == (64, 50)


def test_the_readme_performance_numbers_are_the_committed_benchmarks():
    """The README's performance section quotes the benchmark CSVs of results/bench/ as they came
    out: each throughput ("698k") is a simulator row's agent-decisions per second in thousands,
    each time ("100 ms") and ratio ("1.61x") a number of the PPO benchmark."""
    import csv

    text = README.read_text().split("## Performance", 1)[1].split("\n## ", 1)[0]
    rates = {round(float(r["agent_decisions_per_s"]) / 1000)
             for f in (ROOT / "results/bench").rglob("sim_cpu.csv")
             for r in csv.DictReader(f.open())}  # fmt: skip
    quoted = [int(k) for k in re.findall(r"\b(\d+)k\b", text)]
    assert len(quoted) >= 5 and set(quoted) <= rates, set(quoted) - rates
    ppo = [float(v) for r in csv.DictReader((ROOT / "results/bench/ppo_cpu.csv").open())
           for v in r.values() if re.fullmatch(r"-?\d+(\.\d+)?", v)]  # fmt: skip
    times = [float(t) for t in re.findall(r"\b(\d+) ms\b", text)]
    ratios = [float(x) for x in re.findall(r"\b(\d+\.\d+)x\b", text)]
    assert times and ratios
    for t in times:  # quoted to the millisecond
        assert any(abs(v - t) <= 0.5 for v in ppo), t
    assert set(ratios) <= set(ppo), ratios
    assert "[Performance](docs/performance.md)" in text
