"""The manual's reference pages, generated from the code when the site is built (a mkdocs hook).

``reference/config.md`` lists every config group, its options and presets, and every key with
its type, default, rule and one-line doc; ``reference/commands.md`` every command with its
options. Both read the same field contracts (:func:`crowdexp.params.contracts`) and command
records (:data:`crowdexp.cli.COMMANDS`) that ``crowdexp <command> --help`` prints, so the
reference cannot drift from what runs. ``mkdocs.yml`` names this file under ``hooks:``;
mkdocs calls :func:`on_files`, which adds the pages as generated files (nothing is written
into ``docs/``). ``tests/test_docs.py`` renders the same pages and checks that every key of the
schema is in them.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "src") not in sys.path:  # document this checkout's code, not an installed copy
    sys.path.insert(0, str(ROOT / "src"))

PAGES = {"reference/config.md": "config_reference", "reference/commands.md": "commands_reference"}


# ----------------------------------------------------------------------------------- cells
def _esc(text: str) -> str:
    """Plain text for a markdown table cell."""
    text = " ".join(str(text).split())
    for ch in "\\`*_[]|":
        text = text.replace(ch, "\\" + ch)
    return text.replace("<", "&lt;").replace(">", "&gt;")


def _code(text: str) -> str:
    """``text`` as inline code in a table cell (a backtick inside gets a longer fence)."""
    text = " ".join(str(text).split()).replace("|", "\\|") or '""'
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def _show(value) -> str:
    """A value as the command line writes it (``true``, ``null``, ``[64,64]``)."""
    from crowdexp.config import value_text

    return value_text(value)


def _type(contract) -> str:
    kind = contract.kind
    if kind == "list":
        kind = f"list[{contract.item}]" if contract.item and contract.item != "other" else "list"
    if kind == "other":
        kind = "value"
    return f"{kind} or null" if contract.optional else kind


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _rule(contract) -> str:
    if contract.rule is None and contract.choices is None and contract.kind != "bool":
        return "checked" if contract.check is not None else ""
    return contract.allowed()


def key_rows(schema: type, prefix: str = "", skip: tuple[str, ...] = ()) -> list[tuple]:
    """``(key, type, default, rule, doc)`` of every field of ``schema`` (a dataclass), keys
    prefixed; a field whose default is itself a dataclass is walked (its keys below it)."""
    from crowdexp.params import contracts

    rows = []
    for f in dataclasses.fields(schema):
        if f.name in skip:
            continue
        contract = contracts(schema)[f.name]
        default = _default(f)
        if dataclasses.is_dataclass(default):
            rows += key_rows(type(default), f"{prefix}{f.name}.")
            continue
        shown = "required" if default is dataclasses.MISSING else _show(default)
        rows.append((f"{prefix}{f.name}", _type(contract), shown, _rule(contract), contract.doc))
    return rows


def table(rows: list[tuple]) -> list[str]:
    out = ["| key | type | default | rule | doc |", "|---|---|---|---|---|"]
    for key, kind, default, rule, doc in rows:
        out.append(f"| {_code(key)} | {kind} | {_code(default)} | {_esc(rule)} | {_esc(doc)} |")
    return out


# --------------------------------------------------------------------------- config groups
def _preset_rows(group: str) -> list[str]:
    """One line per YAML preset of ``conf/<group>/``: its option and what it sets."""
    from crowdexp.config import CHOICE_GROUPS, NODES, group_config
    from crowdexp.paths import conf_dir
    from crowdexp.registry import option

    lines = []
    for path in sorted((conf_dir() / group).glob("*.yaml")):
        node = group_config(group, path.stem)
        base = option(group, node.kind).default() if group in CHOICE_GROUPS else NODES[group]()
        mine, theirs = _plain(node), _plain(base)
        sets = [f"{k}={_show(v)}" for k, v in mine.items() if theirs.get(k) != v and k != "kind"]
        comment = [
            ln.lstrip("# ")
            for ln in path.read_text().splitlines()
            if ln.startswith("#") and "@package" not in ln
        ]
        what = f"`{group}={node.kind}`" if group in CHOICE_GROUPS else "the defaults"
        sets_text = ", ".join(f"`{group}.{s}`" for s in sets) or "nothing else"
        doc = f" {_esc(' '.join(comment))}" if comment else ""
        lines.append(f"| `{path.stem}` | {what} | {sets_text} |{doc} |")
    return lines


def _plain(node) -> dict:
    return {f.name: getattr(node, f.name) for f in dataclasses.fields(node)}


def config_reference() -> str:
    """The markdown of ``reference/config.md``."""
    from crowdexp.config import CHOICE_GROUPS, GROUPS, NODES, RunConfig
    from crowdexp.registry import options

    out = [
        "# Configuration reference",
        "",
        "Generated from the code when the site is built (`docs/hooks/reference.py`): every",
        "config group with its options and presets, and every key with its type, default, rule",
        "and one-line doc, read from the field contracts (`crowdexp.params.param`) that",
        "`crowdexp train --help` and the validator read. A key is set on the command line as",
        "`key=value` (`ppo.lr=3e-4`), a group's option as `group=option` (`perception=rays`);",
        "the keys of a choice group depend on the option chosen. See",
        "[Configuration](../configuration.md) for how the pieces fit together.",
        "",
        "## Run keys",
        "",
        "The keys of `RunConfig` itself (`crowdexp.config.RunConfig`), outside any group.",
        "",
        *table(key_rows(RunConfig, skip=GROUPS)),
        "",
    ]
    chosen = _train_defaults()
    for group in GROUPS:
        out += [f"## `{group}`", ""]
        default = f"`crowdexp train` takes `{group}={chosen[group]}` unless told otherwise."
        if group in CHOICE_GROUPS:
            names = ", ".join(f"`{n}`" for n in options(group))
            out += [f"Options: {names} (classes), and the presets below. {default}", ""]
            for name, opt in options(group).items():
                cls = opt.config
                doc = (cls.__doc__ or "").strip()
                doc = "" if doc.startswith(f"{cls.__name__}(") else " ".join(doc.split())
                out += [
                    f"### `{group}={name}`",
                    "",
                    f"Config class: `{cls.__module__}.{cls.__qualname__}`. {doc}".rstrip(),
                    "",
                ]
                out += [*table(key_rows(cls, f"{group}.", skip=("kind",))), ""]
        else:
            cls = NODES[group]
            out += [default, "", f"Config class: `{cls.__module__}.{cls.__qualname__}`.", ""]
            out += [*table(key_rows(cls, f"{group}.")), ""]
        presets = _preset_rows(group)
        if presets:
            out += [
                f"Presets of `conf/{group}/` (`{group}=<name>`):",
                "",
                "| preset | option | sets | note |",
                "|---|---|---|---|",
                *presets,
                "",
            ]
    out += _policy_section()
    return "\n".join(out)


def _train_defaults() -> dict[str, str]:
    """``{group: option}`` of the defaults list of ``conf/config.yaml``."""
    import yaml

    from crowdexp.paths import conf_dir

    chosen = {}
    for entry in yaml.safe_load((conf_dir() / "config.yaml").read_text())["defaults"]:
        if isinstance(entry, dict):
            chosen.update({k: v for k, v in entry.items() if " " not in k})
    return chosen


def _policy_section() -> list[str]:
    from crowdexp.registry import options

    out = [
        "## `policy` (baselines)",
        "",
        "The classical baselines of `crowdexp evaluate` and `crowdexp validate`"
        " (`policy=<name>`); their parameters are set as `policy.<param>=value`.",
        "",
    ]
    for name, opt in options("policy").items():
        cls = opt.config
        out += [
            f"### `policy={name}`",
            "",
            f"Config class: `{cls.__module__}.{cls.__qualname__}`.",
            "",
            *table(key_rows(cls, "policy.", skip=("kind",))),
            "",
        ]
    return out


# -------------------------------------------------------------------------------- commands
def commands_reference() -> str:
    """The markdown of ``reference/commands.md``."""
    from crowdexp.cli import COMMANDS
    from crowdexp.compose import store

    store()
    out = [
        "# Command reference",
        "",
        "Generated from the code when the site is built (`docs/hooks/reference.py`): every",
        "command of `crowdexp.cli.COMMANDS` with its options, from the options dataclass that the",
        "command parses and `crowdexp <command> --help` prints. Options take Hydra's override",
        "grammar (`key=value`, lists `key=[a,b]` or `key=a,b`); a bad value exits with status 2",
        "and one line naming the key and what is allowed.",
        "",
    ]
    for c in COMMANDS:
        module = importlib.import_module(c.module)
        out += [f"## `crowdexp {c.name}`", ""]
        usage = " ".join(
            [f"crowdexp {c.name}", *(p.upper() for p in c.positional), "[key=value ...]"]
        )
        out += ["```text", f"usage: {usage}", "```", ""]
        if c.doc:
            out += [textwrap.fill(_esc(c.doc), 96), ""]
        else:
            out += ["```text", module.HELP.strip(), "```", ""]
        if c.options is None:  # train: a Hydra application over the run config
            out += [
                "Its keys are the run config's: every group and key of the",
                "[configuration reference](config.md). Hydra's flags: `--help`, `--cfg job`,",
                "`-m` / `--multirun`, `--config-dir DIR`, `--hydra-help`.",
                "",
            ]
            continue
        schema = c.schema()
        if c.positional:
            names = ", ".join(f"`{p}`" for p in c.positional)
            out += [f"Leading bare arguments fill {names}.", ""]
        out += [*table(key_rows(schema)), ""]
        extra = getattr(schema, "extra_help", None)
        if extra:
            out += ["```text", extra().strip(), "```", ""]
    return "\n".join(out)


# ----------------------------------------------------------------------------- mkdocs hook
def on_files(files, config):
    """Add the generated reference pages to the site's files."""
    from mkdocs.structure.files import File

    for uri, function in PAGES.items():
        files.append(File.generated(config, uri, content=globals()[function]()))
    return files
