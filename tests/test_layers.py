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


def imported_from(node: ast.ImportFrom, package: str) -> str:
    """The absolute module name of ``from ... import`` in a module of ``package`` (relative
    imports resolved)."""
    base = node.module or ""
    if node.level:
        parent = package.split(".")
        parent = parent[: len(parent) - (node.level - 1)]
        base = ".".join([*parent, base] if base else parent)
    return base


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
            base = imported_from(node, package)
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
    """The registry imports only the errors and the field contracts (``build`` checks every
    config it builds), and the contracts only the errors."""
    path = PACKAGE / "registry.py"
    names = imported_names(path.read_text(), "crowdexp.registry")
    assert {n for n in names if n.startswith("crowdexp")} <= {
        "crowdexp.errors",
        "crowdexp.errors.ConfigError",
        "crowdexp.params",
        "crowdexp.params.check_fields",
    }
    names = imported_names((PACKAGE / "params.py").read_text(), "crowdexp.params")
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
    function ``*_main``), with no exemption: ``crowdexp train`` lives in ``commands/`` too."""
    found = []
    for module, path in library_modules().items():
        for node in ast.parse(path.read_text()).body:
            options = isinstance(node, ast.ClassDef) and node.name.endswith("Options")
            main = isinstance(node, ast.FunctionDef) and node.name.endswith("_main")
            if options or main:
                found.append(f"{module}.{node.name}")
    assert found == []


# --------------------------------------------------------------------- composition at the edge
# The command line composes a run config once, here; below it only typed configs travel
# (crowdexp.config.RunConfig, the options dataclasses, crowdexp.config.Setting), and a variant
# is crowdexp.config.with_values, never a parse of override text.
COMMAND_LINE = ("crowdexp.commands", "crowdexp.compose", "crowdexp.command_options", "crowdexp.cli")
COMPOSING = ("hydra", "crowdexp.compose")
# modules below the edge that still compose or read key=value text, each with its reason
COMPOSING_EXEMPT: dict[str, str] = {}
SPLITS = ("split", "rsplit", "partition", "rpartition")


def in_command_line(module: str) -> bool:
    return any(module == e or module.startswith(e + ".") for e in COMMAND_LINE)


def text_splits(source: str) -> list[str]:
    """Every call that splits text at ``=`` (``s.split("=", 1)``, ``s.partition("=")``,
    ``s.rsplit(sep="=")``), as ``line <n>: <call>``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        if node.func.attr not in SPLITS:
            continue
        seps = [*node.args[:1], *(k.value for k in node.keywords if k.arg == "sep")]
        if any(isinstance(s, ast.Constant) and s.value == "=" for s in seps):
            found.append((node.lineno, f"line {node.lineno}: {ast.unparse(node)}"))
    return [text for _, text in sorted(found)]


def test_the_split_detector_sees_every_spelling():
    source = """
key, _, value = arg.partition("=")
head = arg.split("=", 1)[0]
tail = arg.rsplit(sep="=")
parts = key.split(".")
text = "a=b"
"""
    assert [hit.split(":")[0] for hit in text_splits(source)] == ["line 2", "line 3", "line 4"]


def below_the_command_line() -> dict[str, Path]:
    modules = {m: p for m, p in library_modules().items() if not in_command_line(m)}
    assert {"crowdexp.experiments.study", "crowdexp.runs.evaluate", "crowdexp.config",
            "crowdexp.experiments.sweep.worker"} <= set(modules)  # fmt: skip
    assert not any(in_command_line(m) for m in modules)
    return modules


def test_only_the_command_line_composes_or_reads_override_text():
    """Below the edge (COMMAND_LINE) no module imports Hydra or crowdexp.compose, nor splits
    ``key=value`` text by hand; the exemptions are named, with their reasons, above."""
    found = []
    for module, path in below_the_command_line().items():
        if module in COMPOSING_EXEMPT:
            continue
        source = path.read_text()
        names = imported_names(source, module, path.name == "__init__.py")
        found += [f"{module} imports {name}" for name in _hits(names, COMPOSING)]
        found += [f"{module} {hit}" for hit in text_splits(source)]
    assert found == []


def test_the_exemptions_are_still_needed():
    """An exemption that no longer composes nor splits text goes from the list."""
    modules = library_modules()
    for module, reason in COMPOSING_EXEMPT.items():
        assert reason and module in modules, module
        source = modules[module].read_text()
        names = imported_names(source, module)
        assert _hits(names, COMPOSING) or text_splits(source), module


def test_the_command_line_modules_import_each_other_one_way():
    """compose (the one parser) imports none of the command-line modules that build on it:
    command_options, commands/, cli; so the arrows of the edge go one way, with no circle."""
    path = PACKAGE / "compose.py"
    names = imported_names(path.read_text(), "crowdexp.compose")
    above = ("crowdexp.command_options", "crowdexp.commands", "crowdexp.cli")
    assert _hits(names, above) == []


def test_run_identity_lives_in_runs():
    """What names a run (its fingerprint, its directory, the keys that only say how it runs) is
    run management's, in crowdexp.runs.identity, not the config module's."""
    import crowdexp.config as config
    import crowdexp.runs.identity as identity

    for name in ("fingerprint", "run_directory", "RUNTIME_KEYS", "EXTENDABLE_KEYS"):
        assert hasattr(identity, name) and not hasattr(config, name), name


# ------------------------------------------------------------------------------ private names
# A name with a leading underscore is its module's own: no other module of the package imports
# it (``from crowdexp.x import _name``) or reaches for it (``x._name`` on an imported crowdexp
# module). What two modules share is public (the plotting layer crowdexp.viz.plot, the
# simulator's crowdexp.sim.physics.const, ...). Each exemption would name its reason here.
PRIVATE_EXEMPT: dict[tuple[str, str], str] = {}


def is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def is_module(name: str) -> bool:
    """Whether the dotted name ``crowdexp....`` is a module or package of this package."""
    if name != "crowdexp" and not name.startswith("crowdexp."):
        return False
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def private_uses(source: str, module: str, is_package: bool = False) -> list[tuple[str, str]]:
    """(imported module, private name) for every private name of another crowdexp module that
    ``source`` (the module ``module``) imports or reads as an attribute, at any depth."""
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(source)
    modules: dict[str, str] = {}  # local name -> the crowdexp module it is bound to
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = imported_from(node, package)
            if not is_module(base):
                continue
            for alias in node.names:
                if is_private(alias.name) and base != module:
                    found.add((base, alias.name))
                if is_module(f"{base}.{alias.name}"):
                    modules[alias.asname or alias.name] = f"{base}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and is_module(alias.name):
                    modules[alias.asname] = alias.name
                elif alias.name.startswith("crowdexp"):
                    modules["crowdexp"] = "crowdexp"
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and is_private(node.attr)):
            continue
        chain, value = [], node.value  # `a.b.c._x`: the module a.b.c, through its local name a
        while isinstance(value, ast.Attribute):
            chain.insert(0, value.attr)
            value = value.value
        if isinstance(value, ast.Name) and value.id in modules:
            target = ".".join([modules[value.id], *chain])
            if is_module(target) and target != module:
                found.add((target, node.attr))
    return sorted(found)


def test_the_private_name_detector_sees_every_spelling():
    source = """
from crowdexp.sim.physics import _const, EPS
from ..scenarios import _rejection_sample
from crowdexp.analysis.study import cells as sc
import crowdexp.sim.world as world
import crowdexp.sim.reward
from crowdexp.sim.world import _self_private_of_world
def f(obj):
    from crowdexp.sim import physics
    return sc._text(1), world._x, physics._sq, crowdexp.sim.reward._r, obj._ok, sc.__name__
"""
    found = private_uses(source, "crowdexp.sim.world.thing")
    assert found == [
        ("crowdexp.analysis.study.cells", "_text"),
        ("crowdexp.sim.physics", "_const"),
        ("crowdexp.sim.physics", "_sq"),
        ("crowdexp.sim.reward", "_r"),
        ("crowdexp.sim.scenarios", "_rejection_sample"),
        ("crowdexp.sim.world", "_self_private_of_world"),
        ("crowdexp.sim.world", "_x"),
    ]
    # a module's own private names, and another package's, are no one's business here
    assert (
        private_uses("from crowdexp.sim.world import _w\nimport os\nos._exit", "crowdexp.sim.world")
        == []
    )


def all_modules() -> dict[str, Path]:
    """Every module of the package, the command-line edge included."""
    return {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def test_no_module_uses_another_modules_private_names():
    """No module of the package (commands/ and cli.py included) imports or reads another
    module's private name; an exemption names its reason in PRIVATE_EXEMPT (none today)."""
    found = []
    for module, path in all_modules().items():
        for target, name in private_uses(path.read_text(), module, path.name == "__init__.py"):
            if (module, f"{target}.{name}") not in PRIVATE_EXEMPT:
                found.append(f"{module} uses {target}.{name}")
    assert found == []


def test_the_private_name_exemptions_are_reasoned_and_still_needed():
    """An exemption whose module no longer uses the private name goes from the list."""
    modules = all_modules()
    for (module, name), reason in PRIVATE_EXEMPT.items():
        assert reason and module in modules, module
        path = modules[module]
        target, _, private = name.rpartition(".")
        uses = private_uses(path.read_text(), module, path.name == "__init__.py")
        assert (target, private) in uses, (module, name)
