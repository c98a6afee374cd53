"""The manual builds strictly, and its generated reference lists every key of the code.

The site is built as ``make docs`` builds it (``mkdocs build --strict``): a warning (a broken
link or anchor, a page missing from the nav, a Python object mkdocstrings cannot find) fails
the build and this test. The reference pages come from ``docs/hooks/reference.py``; the keys
are walked here from the schema on their own (``RunConfig``, every registered option of every
group, the baselines, every command's options), so a key the generator missed fails.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HOOK = ROOT / "docs" / "hooks" / "reference.py"


def _hook():
    spec = importlib.util.spec_from_file_location("docs_reference", HOOK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _mkdocs() -> list[str]:
    pytest.importorskip("mkdocs", reason="the docs extra is not installed (make install)")
    pytest.importorskip("mkdocstrings_handlers.python")
    pytest.importorskip("material")
    return [sys.executable, "-m", "mkdocs"]


def test_the_manual_builds_strictly(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT / "src")}
    r = subprocess.run([*_mkdocs(), "build", "--strict", "-d", str(site)], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    for page in ("index.html", "reference/config/index.html", "reference/commands/index.html",
                 "reference/api/index.html", "reliability/index.html"):  # fmt: skip
        assert (site / page).stat().st_size > 0, page
    assert "RunConfig" in (site / "reference/api/index.html").read_text()


def test_a_broken_link_fails_the_strict_build(tmp_path):
    """The check above can fail: the same build with one dead link is refused."""
    copy = tmp_path / "repo"
    shutil.copytree(ROOT / "docs", copy / "docs")
    shutil.copy(ROOT / "mkdocs.yml", copy / "mkdocs.yml")
    (copy / "src").symlink_to(ROOT / "src")
    page = copy / "docs" / "physics.md"
    page.write_text(page.read_text() + "\nSee [nowhere](no-such-page.md).\n")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT / "src")}
    r = subprocess.run([*_mkdocs(), "build", "--strict", "-d", str(tmp_path / "site")],
                       cwd=copy, env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode != 0
    assert "no-such-page.md" in r.stderr


def _keys(schema: type, prefix: str = "", skip=()) -> set[str]:
    out = set()
    for f in dataclasses.fields(schema):
        if f.name in skip:
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out |= _keys(type(default), f"{prefix}{f.name}.")
        else:
            out.add(f"{prefix}{f.name}")
    return out


def test_every_key_of_the_code_is_in_the_generated_reference():
    from crowdexp.cli import COMMANDS
    from crowdexp.config import CHOICE_GROUPS, GROUPS, NODES, RunConfig, group_names
    from crowdexp.registry import options

    hook = _hook()
    config, commands = hook.config_reference(), hook.commands_reference()
    expected = _keys(RunConfig, skip=GROUPS)
    for group in CHOICE_GROUPS:
        for name, opt in options(group).items():
            expected |= _keys(opt.config, f"{group}.", skip=("kind",))
            assert f"### `{group}={name}`" in config, f"{group}={name}"
        for name in group_names(group):  # options and presets
            assert f"`{name}`" in config, f"{group}={name}"
    for group, cls in NODES.items():
        expected |= _keys(cls, f"{group}.")
    for name in options("policy"):
        expected |= _keys(options("policy")[name].config, "policy.", skip=("kind",))
    missing = sorted(k for k in expected if f"| `{k}` |" not in config)
    assert not missing, f"keys of the code missing from reference/config.md: {missing}"
    assert len(expected) > 80
    sections = commands.split("\n## ")[1:]
    for c in COMMANDS:
        (section,) = [s for s in sections if s.startswith(f"`crowdexp {c.name}`")]
        if c.options is None:
            continue
        missing = sorted(k for k in _keys(c.schema()) if f"| `{k}` |" not in section)
        assert not missing, f"options of crowdexp {c.name} missing from the reference: {missing}"


def test_the_reference_says_what_the_contract_says():
    """A key's row carries its default, rule and doc as the field contract has them."""
    from crowdexp.params import contracts
    from crowdexp.rl.ppo import PPOConfig

    config = _hook().config_reference()
    (row,) = [line for line in config.splitlines() if line.startswith("| `ppo.lr` |")]
    contract = contracts(PPOConfig)["lr"]
    assert f"`{PPOConfig().lr}`" in row and "float" in row
    assert contract.allowed().split(" in ")[0] in row
    assert " ".join(contract.doc.split()[:3]) in row
