"""Every command's options: one parser (Hydra's grammar), --help from the options dataclass."""

from __future__ import annotations

import dataclasses

import pytest

from crowdexp.cli import OPTIONS, main
from crowdexp.command_options import parse_command
from crowdexp.commands.bench import BenchOptions
from crowdexp.commands.evaluate import EvaluateOptions
from crowdexp.commands.figures import RenderOptions
from crowdexp.commands.run import StudyOptions
from crowdexp.commands.validate import ValidateOptions
from crowdexp.errors import ConfigError


def _schema(command: str):
    return OPTIONS[command].schema()


@pytest.mark.parametrize("flag", ["--help", "-h"])
@pytest.mark.parametrize("command", sorted(OPTIONS))
def test_every_command_answers_help_with_its_options(command, flag, capsys):
    assert main([*command.split(), flag]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: crowdexp {command}")
    schema = _schema(command)
    for f in dataclasses.fields(schema):
        assert f"  {f.name}=" in out, (command, f.name)
    assert "lists [a,b]" in out


def test_help_anywhere_on_the_line_and_of_both_analyses(capsys):
    assert main(["evaluate", "some/run", "episodes=2", "--help"]) == 0
    assert "episodes=4" in capsys.readouterr().out  # the default, nothing was run
    assert main(["analyze", "--help"]) == 0
    out = capsys.readouterr().out
    assert "crowdexp analyze reward-model" in out and "crowdexp analyze study" in out


@pytest.mark.parametrize("command", sorted(OPTIONS))
def test_every_number_of_every_command_has_a_rule(command):
    """A numeric option needs a rule in its contract (``param(..., ge=..., le=...)``)."""
    import typing

    from crowdexp.params import rules as rules_of

    schema = _schema(command)
    hints = typing.get_type_hints(schema)
    rules = rules_of(schema)
    numeric = []
    for f in dataclasses.fields(schema):
        args = [hints[f.name], *typing.get_args(hints[f.name])]
        args += [a for x in args for a in typing.get_args(x)]
        if any(a in (int, float) for a in args) and hints[f.name] is not bool:
            numeric.append(f.name)
    elsewhere = RULED_ELSEWHERE.get(command, set())
    assert sorted(set(numeric) - set(rules) - elsewhere) == []


# options whose numbers are ruled by a table of their own, not by one field contract
RULED_ELSEWHERE = {"sweep": {"pruner_params"}}  # per pruner: experiments.sweep.pruning.PARAMS


def test_a_hydra_list_and_its_other_spellings_agree():
    as_list = parse_command(BenchOptions, ["scenarios=[circle12,crossway50]"], "bench")
    as_sweep = parse_command(BenchOptions, ["scenarios=circle12,crossway50"], "bench")
    assert as_list.scenarios == as_sweep.scenarios == ["circle12", "crossway50"]
    one = parse_command(BenchOptions, ["scenarios=circle12", "batches=64"], "bench")
    assert one.scenarios == ["circle12"] and one.batches == [64]
    assert parse_command(BenchOptions, ["quick=true"], "bench").batches == [1, 64]
    assert parse_command(BenchOptions, ["quick=true", "batches=[8]"], "bench").batches == [8]


def test_plus_and_tilde():
    opts = parse_command(EvaluateOptions, ["policy=orca", "+episodes=3"], "evaluate")
    assert opts.episodes == 3
    opts = parse_command(EvaluateOptions, ["policy=orca", "episodes=3", "~episodes"], "evaluate")
    assert opts.episodes == 4  # back to the default
    with pytest.raises(ConfigError, match="unknown key 'foo'"):
        parse_command(EvaluateOptions, ["policy=orca", "+foo=1"], "evaluate")


def test_positional_arguments():
    opts = parse_command(ValidateOptions, ["fd", "policy=orca"], "validate", ("check",))
    assert opts.check == "fd" and opts.policy == ["orca"]
    opts = parse_command(RenderOptions, [".", "/tmp", "fps=5"], "render", ("run_dirs",))
    assert opts.run_dirs == [".", "/tmp"] and opts.fps == 5
    with pytest.raises(ConfigError, match="'b' is not of the form key=value"):
        parse_command(EvaluateOptions, ["a", "b"], "evaluate", ("run_dir",))


def test_an_option_named_like_a_config_group():
    # Hydra's compose reads dynamics= and experiment= as choices of a config group
    assert parse_command(BenchOptions, ["dynamics=cart_vel"], "bench").dynamics == "cart_vel"
    assert parse_command(StudyOptions, ["experiment=exponent"], "run").experiment == "exponent"
    with pytest.raises(ConfigError, match="dynamics='warp'"):
        parse_command(BenchOptions, ["dynamics=warp"], "bench")


@pytest.mark.parametrize(
    "args, words",
    [
        (["episodes=abc"], ["episodes='abc'", "allowed", "integer"]),
        (["episodes=0"], ["episodes=0", "allowed", "[1, 10000]"]),
        (["episodes=[1,2]"], ["episodes", "one value"]),
        (["episodes=1,,2"], ["episodes", "cannot be read", "allowed"]),
        (["trajectory=maybe"], ["trajectory", "true, false"]),
    ],
)
def test_bad_values_name_the_key_the_value_and_what_is_allowed(args, words):
    with pytest.raises(ConfigError) as e:
        parse_command(EvaluateOptions, ["policy=orca", *args], "evaluate")
    message = str(e.value)
    assert "\n" not in message
    for w in words:
        assert w in message, (w, message)


def test_a_comma_list_keeps_items_as_typed():
    @dataclasses.dataclass
    class Listing:
        items: list[str] = dataclasses.field(default_factory=list)

    typed = ["none:outputs/a", "median:b/c", "x@y", "null", "true"]
    assert parse_command(Listing, ["items=" + ",".join(typed)], "t").items == typed
    assert parse_command(Listing, [f"items=[{','.join(typed[:3])}]"], "t").items == typed[:3]
