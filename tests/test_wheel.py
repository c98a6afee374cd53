"""The package installs anywhere: a wheel (not an editable install) carries its Hydra config.

Builds the wheel from this checkout, installs it into a fresh virtual environment (the
dependencies come from the test environment's site-packages through a path file, so nothing is
downloaded; crowdexp itself only from the wheel), and runs the command line and the simulator's
preset lookup there, in a folder outside the checkout and without ``CROWDEXP_CONF``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if k not in ("CROWDEXP_CONF", "PYTHONPATH")}
    source = tmp / "source"  # a copy: building writes build/ and egg-info next to the sources
    shutil.copytree(ROOT / "src", source / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))  # fmt: skip
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                  "-q", "-w", tmp / "dist", source], tmp, env)  # fmt: skip
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = (tmp / "dist").glob("crowdexp-*.whl")
    target = tmp / "venv"
    venv.create(target, with_pip=False)
    python = target / "bin" / "python"
    installed = _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps",
                      "--no-index", "-q", wheel], tmp, env)  # fmt: skip
    assert installed.returncode == 0, installed.stderr[-2000:]
    site = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                tmp, env).stdout.strip()  # fmt: skip
    # the dependencies from here (a plain path entry: the editable crowdexp's finder is not run)
    Path(site, "zz_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return target, env


def test_the_wheel_ships_conf_and_composes_outside_the_checkout(wheel_env, tmp_path):
    target, env = wheel_env
    python = target / "bin" / "python"
    where = _run([python, "-c", "import crowdexp.paths as p; print(p.__file__, p.conf_dir())"],
                 tmp_path, env)  # fmt: skip
    assert where.returncode == 0, where.stderr[-2000:]
    module, conf = where.stdout.split()
    assert Path(module).is_relative_to(target) and not Path(module).is_relative_to(ROOT)
    assert Path(conf).is_relative_to(target) and (Path(conf) / "config.yaml").is_file()
    shipped = {p.relative_to(conf).as_posix() for p in Path(conf).rglob("*.yaml")}
    in_repo = {p.relative_to(ROOT / "conf").as_posix() for p in (ROOT / "conf").rglob("*.yaml")}
    assert shipped == in_repo  # every group, preset, experiment and sweep space
    cfg = _run([target / "bin" / "crowdexp", "train", "+dynamics=polar_vel", "--cfg", "job"],
               tmp_path, env)  # fmt: skip
    assert cfg.returncode == 0, cfg.stderr[-2000:]
    assert "kind: polar_vel" in cfg.stdout and "name: circle12" in cfg.stdout
    code = (
        "from crowdexp.sim.scenarios import make_scenario as m; s = m('circle12'); "
        "print(s.n_agents, s.radius)"
    )
    sim = _run([python, "-c", code], tmp_path, env)
    assert sim.returncode == 0, sim.stderr[-2000:]
    assert sim.stdout.split() == ["12", "6.0"]
    assert not list(tmp_path.iterdir())  # --cfg job and a preset lookup write nothing
