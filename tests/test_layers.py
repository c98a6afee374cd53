"""Layering of the package, checked on the source with ``ast`` (every import, including the
lazy ones inside functions, and ``importlib.import_module("...")`` with a literal name).

- The simulator (``crowdexp/sim/``) imports neither the pictures nor the configuration layer:
  it is a library of tensors that the CLI, training and the adapters (``crowdexp.pettingzoo``)
  build on.
- The learning code (``crowdexp/rl/``) does not import the configuration layer either: run
  management (``crowdexp/runs/``) and the experiments (``crowdexp/experiments/``) live above
  both.
- The library (everything but ``crowdexp/commands/`` and ``crowdexp/cli.py``) does not import
  the command-line edge, and defines no command's options class or entry point.
- The registry (``crowdexp/registry.py``), which ``sim/`` and ``rl/`` may import, imports
  nothing of crowdexp but its errors.
"""

from __future__ import annotations

import ast
from pathlib import Path

import crowdexp

PACKAGE = Path(crowdexp.__file__).resolve().parent  # src/crowdexp
CONFIG_LAYER = ("crowdexp.config", "crowdexp.compose", "crowdexp.cli", "hydra")
SIM_FORBIDDEN = ("crowdexp.viz", *CONFIG_LAYER)
RL_FORBIDDEN = CONFIG_LAYER


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_names(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module name that ``source`` (the module ``module``) may import, at any depth of
    the tree: ``import a.b`` gives a.b; ``from a import b`` gives a and a.b (b may be a
    submodule); relative imports are resolved against ``module``."""
    package = module if is_package else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[: len(parent) - (node.level - 1)]
                base = ".".join([*parent, base] if base else parent)
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
        elif (
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and (
                (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                or (
                    isinstance(node.func, ast.Name)
                    and node.func.id in ("import_module", "__import__")
                )
            )
        ):
            names.add(node.args[0].value)
    return names


def _hits(names: set[str], forbidden: tuple[str, ...]) -> list[str]:
    """The names in (or under) a forbidden module, shortest only (``from a import b`` is one
    import of a, not also one of a.b)."""

    def under(name: str, prefix: str) -> bool:
        return name == prefix or name.startswith(prefix + ".")

    hits = {n for n in names if any(under(n, f) for f in forbidden)}
    return sorted(n for n in hits if not any(h != n and under(n, h) for h in hits))


def violations(subpackage: str, forbidden: tuple[str, ...], exempt=frozenset()) -> set:
    """(module, imported name) for every forbidden import of a module under ``subpackage``."""
    out = set()
    for path in sorted((PACKAGE / subpackage).rglob("*.py")):
        module = module_name(path)
        if module in exempt:
            continue
        names = imported_names(path.read_text(), module, path.name == "__init__.py")
        out.update((module, name) for name in _hits(names, forbidden))
    return out


def test_the_walk_sees_lazy_relative_and_dynamic_imports():
    source = """
import os
from crowdexp import viz
def render():
    from crowdexp.viz.scene import render_rgb
    from ..config import RunConfig
    import hydra.core
class A:
    def m(self):
        importlib.import_module("crowdexp.compose")
"""
    names = imported_names(source, "crowdexp.sim.thing")
    assert {"os", "crowdexp.viz", "crowdexp.viz.scene", "crowdexp.config", "hydra.core"} <= names
    assert "crowdexp.compose" in names
    assert _hits(names, SIM_FORBIDDEN) == [
        "crowdexp.compose",
        "crowdexp.config",
        "crowdexp.viz",
        "hydra.core",
    ]
    assert _hits({"crowdexp.vizier", "hydration"}, SIM_FORBIDDEN) == []  # whole names only


def test_the_simulator_imports_no_pictures_and_no_configuration():
    assert list((PACKAGE / "sim").rglob("*.py")), "no simulator sources found"
    assert sorted(violations("sim", SIM_FORBIDDEN)) == []


def test_the_learning_code_imports_no_configuration():
    assert list((PACKAGE / "rl").rglob("*.py")), "no learning sources found"
    assert sorted(violations("rl", RL_FORBIDDEN)) == []


def test_the_registry_is_a_leaf():
    path = PACKAGE / "registry.py"
    names = imported_names(path.read_text(), "crowdexp.registry")
    assert {n for n in names if n.startswith("crowdexp")} <= {
        "crowdexp.errors",
        "crowdexp.errors.ConfigError",
    }


EDGE = ("crowdexp.commands", "crowdexp.cli")


def library_modules() -> dict[str, Path]:
    """Every module of the package but the command-line edge (``commands/``, ``cli.py``)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        module = module_name(path)
        if not any(module == e or module.startswith(e + ".") for e in EDGE):
            out[module] = path
    return out


def test_the_library_does_not_import_the_command_line_edge():
    """Commands (crowdexp.commands, crowdexp.cli) call the library, never the other way round."""
    modules = library_modules()
    for sub in ("sim", "rl", "analysis", "baselines", "viz", "runs", "experiments", "pettingzoo"):
        assert any(m.startswith(f"crowdexp.{sub}.") for m in modules), sub
    assert {"crowdexp.experiments.bench", "crowdexp.experiments.study",
            "crowdexp.experiments.sweep.worker", "crowdexp.config"} <= set(modules)  # fmt: skip
    found = set()
    for module, path in modules.items():
        names = imported_names(path.read_text(), module, path.name == "__init__.py")
        found.update((module, name) for name in _hits(names, EDGE))
    assert sorted(found) == []


def test_options_classes_and_entry_points_live_in_the_edge():
    """No library module defines a command's options (a class ``*Options``) or entry point (a
    function ``*_main``); ``crowdexp.app`` (``crowdexp train``, a Hydra application) aside."""
    found = []
    for module, path in library_modules().items():
        if module == "crowdexp.app":
            continue
        for node in ast.parse(path.read_text()).body:
            options = isinstance(node, ast.ClassDef) and node.name.endswith("Options")
            main = isinstance(node, ast.FunctionDef) and node.name.endswith("_main")
            if options or main:
                found.append(f"{module}.{node.name}")
    assert found == []
