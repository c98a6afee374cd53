"""The real command line, with tiny budgets: smoke runs, resume, config errors."""

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from crowdexp.cli import main
from crowdexp.compose import compose_run, group_options
from crowdexp.config import CHOICE_GROUPS, GROUPS, RunConfig
from crowdexp.errors import ConfigError
from crowdexp.paths import conf_dir
from crowdexp.registry import option, options
from crowdexp.runs.train import train
from crowdexp.sim.observations import RaysConfig
from crowdexp.sim.scenarios import CircleConfig, make_scenario

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = ["ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512", "max_steps=12",
        "eval_episodes=1", "scenario=circle6", "ppo.num_envs=1", "progress=false"]  # fmt: skip


def test_defaults_compose_to_the_reference_run():
    cfg = compose_run([])
    assert (cfg.scenario.name, cfg.perception.kind, cfg.frame.kind, cfg.dynamics.kind) == (
        "circle12", "agents", "egocentric", "polar_vel"
    )  # fmt: skip
    assert cfg.ppo.lr == 8.75e-5 and cfg.ppo.epochs == 20 and cfg.ppo.num_envs == 2
    assert cfg == RunConfig()  # the Python API and the command line share one set of defaults


def test_plus_and_plain_group_overrides_agree():
    a = compose_run(["+dynamics=cart_acc", "reward.c_e=2", "ppo.lr=3e-4", "perception=rays"])
    b = compose_run(["dynamics=cart_acc", "reward.c_e=2", "ppo.lr=3e-4", "perception=rays"])
    assert a == b
    assert a.dynamics.kind == "cart_acc" and a.reward.c_e == 2.0 and a.perception.kind == "rays"
    c = compose_run(["scenario=crossway50"])
    assert c.scenario.n_agents == 50 and c.ppo.num_envs == 1  # its reference count (SPEC 8)


def test_the_python_api_and_the_command_line_train_the_same_run_from_the_same_words(tmp_path):
    from crowdexp.runs.identity import fingerprint
    from crowdexp.sim.scenarios import REFERENCE_ENVS, preset, preset_names

    for name in preset_names():  # scenario presets hold scenario keys only; envs: one table
        text = (Path(conf_dir()) / "scenario" / f"{name}.yaml").read_text()
        assert "ppo" not in text and "num_envs" not in text, name
        api, cli = RunConfig(scenario=preset(name)), compose_run([f"scenario={name}"])
        assert api == cli and api.ppo.num_envs == REFERENCE_ENVS[name], name
    assert compose_run(["scenario=circle6", "ppo.num_envs=1"]).ppo.num_envs == 1  # given: kept
    # trained from both routes: the same metrics and parameters
    tiny = dict(iterations=2, epochs=1, minibatch_size=512)
    api = RunConfig(scenario=preset("circle6"), max_steps=20, eval_episodes=1, progress=False,
                    ppo=dataclasses.replace(RunConfig().ppo, **tiny, num_envs=None))  # fmt: skip
    api.run_dir = str(tmp_path / "api")
    cli = compose_run(["scenario=circle6", "max_steps=20", "eval_episodes=1", "progress=false",
                       "ppo.iterations=2", "ppo.epochs=1", "ppo.minibatch_size=512",
                       f"run_dir={tmp_path / 'cli'}"])  # fmt: skip
    assert api.ppo.num_envs == cli.ppo.num_envs == 4 and fingerprint(api) == fingerprint(cli)
    a, b = train(api), train(cli)
    assert a["sampled"] == b["sampled"]
    rows = [(tmp_path / d / "metrics.csv").read_text().splitlines() for d in ("api", "cli")]
    assert len(rows[0]) == len(rows[1]) == 3  # a header and 2 iterations
    columns = rows[0][0].split(",")
    keep = [i for i, c in enumerate(columns) if "time" not in c and not c.endswith("_s")]
    assert [[r.split(",")[i] for i in keep] for r in rows[0]] == [
        [r.split(",")[i] for i in keep] for r in rows[1]
    ]


def test_every_group_option_composes_and_the_registry_feeds_hydra():
    for group in CHOICE_GROUPS:
        assert set(options(group)) <= set(group_options(group))  # registered = Hydra options
    for group in GROUPS:
        for name in group_options(group):
            cfg = compose_run([f"{group}={name}"])  # every option composes and validates
            node = getattr(cfg, group)
            if group in CHOICE_GROUPS:
                assert isinstance(node, option(group, node.kind).config)


def test_presets_hold_only_what_differs_from_their_kind():
    # circle12 is the circle kind's defaults: its YAML names the kind and the preset's label
    assert compose_run(["scenario=circle12"]).scenario == CircleConfig(name="circle12")
    assert compose_run(["scenario=circle"]).scenario == CircleConfig()
    circle6 = compose_run(["scenario=circle6"]).scenario
    assert make_scenario("circle6").radius == 3.0 == circle6.radius
    rays = compose_run(["perception=rays", "perception.n_rays=9"]).perception
    assert rays == RaysConfig(n_rays=9)


@pytest.mark.parametrize(
    "override, words",
    [
        ("dynamics=polar_velx", ["dynamics", "polar_vel", "cart_acc"]),
        ("perception=lidar", ["perception", "rays", "hybrid"]),
        ("ppo.lrr=1e-3", ["ppo.lrr", "lr"]),
        ("ppo.lr=-1", ["ppo.lr"]),
        ("ppo.lr=fast", ["ppo.lr"]),
        ("scenario.n_agents=0", ["scenario.n_agents"]),
        ("scenario.n_agents=400", ["scenario.n_agents", "fit"]),
        ("scenario.formation=grid", ["scenario.formation", "radius", "scenario=circle"]),
        ("perception.n_rays=3", ["perception.n_rays", "k_neighbours"]),
        ("model.activation=gelu", ["activation", "tanh"]),
        ("device=tpu", ["device", "cpu"]),
        ("seed=1,2", ["-m"]),
        pytest.param(
            "device=cuda",
            ["device", "CUDA"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present"),
        ),
    ],
)
def test_bad_input_is_one_line_naming_the_key(override, words, capsys):
    if override == "seed=1,2":
        override = "ppo.lr=1e-3,1e-4"  # a comma list without -m
    assert main(["train", override]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    for w in words:
        assert w in err


def test_bad_input_through_the_installed_entry_point():
    r = subprocess.run(
        [sys.executable, "-m", "crowdexp.cli", "train", "dynamics=nope"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "allowed values" in r.stderr


def _run_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.glob("**/config.yaml") if p.parent.name != ".hydra")


@pytest.mark.parametrize("dynamics", sorted(options("dynamics")))
def test_smoke_run_every_dynamics(tmp_path, dynamics):
    assert main(["train", f"dynamics={dynamics}", f"out_root={tmp_path}", *TINY]) == 0
    (run,) = _run_dirs(tmp_path)
    assert run.name.startswith("seed0-")
    assert {"config.yaml", "metrics.csv", "summary.json", "checkpoint.pt", "trajectory.npz"} <= {
        p.name for p in run.iterdir()
    }
    assert (run / "tb").is_dir()
    assert {"config.yaml", "overrides.yaml"} <= {p.name for p in (run / ".hydra").iterdir()}


@pytest.mark.parametrize("perception", sorted(options("perception")))
@pytest.mark.parametrize("frame", ["absolute", "relative"])
def test_smoke_run_every_perception(tmp_path, perception, frame):
    args = [f"perception={perception}", f"frame={frame}", f"out_root={tmp_path}", *TINY]
    assert main(["train", *args]) == 0
    summary = json.loads(next(tmp_path.glob("*/*/seed0-*/summary.json")).read_text())
    assert set(summary["sampled"]) >= {"reward", "energy", "success_rate", "contacts_per_agent"}
    assert set(summary["mean_action"]) == set(summary["sampled"])


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_resume_continues_without_losing_or_duplicating(tmp_path):
    run = tmp_path / "run"  # its own directory: a run is never written beside other files
    base = compose_run([*TINY, "ppo.iterations=4", "checkpoint_every=2", f"run_dir={run}"])
    full = compose_run([*TINY, "ppo.iterations=4", f"run_dir={tmp_path / 'ref'}"])
    train(full)
    # an interrupted run: 3 iterations logged, checkpoint after 2
    part = compose_run([*TINY, "ppo.iterations=3", "checkpoint_every=2", f"run_dir={run}"])
    train(part)
    (run / "summary.json").unlink()
    base.resume = True
    train(base)
    rows, ref = _rows(run), _rows(tmp_path / "ref")
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    # seeds derive from (seed, iteration): the resumed run equals the uninterrupted one
    for a, b in zip(rows, ref, strict=True):
        assert float(a["reward"]) == pytest.approx(float(b["reward"]), rel=1e-5)
    # CPU seconds accumulate across the resume like the wall time: positive, increasing
    cpu = [float(r["cpu_time"]) for r in rows]
    assert 0 < cpu[0] < cpu[1] < cpu[2] < cpu[3]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["train_cpu_s"] == pytest.approx(cpu[3])


def test_a_larger_iteration_count_extends_a_finished_run(tmp_path):
    run = [*TINY, f"run_dir={tmp_path}"]
    train(compose_run([*run, "ppo.iterations=2"]))
    summary = train(compose_run([*run, "ppo.iterations=3", "resume=true"]))
    assert summary["iterations"] == 3
    assert [int(r["iteration"]) for r in _rows(tmp_path)] == [0, 1, 2]
    with pytest.raises(ConfigError, match="fewer than the 3 iterations"):
        train(compose_run([*run, "ppo.iterations=2", "resume=true"]))
    with pytest.raises(ConfigError, match=r"another config: reward\.c_e"):
        train(compose_run([*run, "ppo.iterations=3", "resume=true", "reward.c_e=2"]))


def test_run_directories_are_never_silently_overwritten(tmp_path, capsys):
    # the README's example: another config goes to another directory, the default run stays
    assert main(["train", f"out_root={tmp_path}", *TINY]) == 0
    (default,) = _run_dirs(tmp_path)
    before = (default / "metrics.csv").read_text()
    assert main(["train", f"out_root={tmp_path}", *TINY, "reward.c_e=2", "ppo.lr=3e-4"]) == 0
    assert len(_run_dirs(tmp_path)) == 2 and (default / "metrics.csv").read_text() == before
    # the same config again: refused, unless resume=true (returns it) or overwrite=true
    capsys.readouterr()
    assert main(["train", f"out_root={tmp_path}", *TINY]) == 2
    assert "resume=true" in capsys.readouterr().err
    assert main(["train", f"out_root={tmp_path}", *TINY, "resume=true"]) == 0
    # an explicit directory holding another config: refused before Hydra writes anything
    hydra_overrides = (default / ".hydra" / "overrides.yaml").read_text()
    assert main(["train", f"hydra.run.dir={default}", *TINY, "reward.c_c=1"]) == 2
    assert "another config" in capsys.readouterr().err
    assert (default / ".hydra" / "overrides.yaml").read_text() == hydra_overrides
    # the Python API follows the same rule
    with pytest.raises(ConfigError, match="already holds this run"):
        train(compose_run([f"out_root={tmp_path}", *TINY]))


def test_hydra_run_dir_sets_the_run_directory(tmp_path):
    assert main(["train", f"hydra.run.dir={tmp_path / 'mine'}", *TINY]) == 0
    assert (tmp_path / "mine" / "summary.json").is_file()
    assert (tmp_path / "mine" / ".hydra" / "overrides.yaml").is_file()


def test_help_and_cfg_job_do_not_run(tmp_path, capsys):
    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    for word in ("scenario: circle", "crossway50", "perception: agents", "polar_vel", "seed",
                 "ppo:", "--multirun"):  # fmt: skip
        assert word in out
    assert main(["train", "--cfg", "job", "scenario=crossway50", f"out_root={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "kind: crossway" in out and "n_agents: 50" in out
    assert not any(tmp_path.iterdir())


def test_multirun_launches_jobs_through_joblib(tmp_path):
    args = ["-m", "seed=0,1", "dynamics=polar_vel,cart_vel", "n_jobs=2", *TINY]
    assert main(["train", *args, f"hydra.sweep.dir={tmp_path}"]) == 0
    runs = _run_dirs(tmp_path)
    assert len(runs) == 4 and all((r / ".hydra" / "overrides.yaml").is_file() for r in runs)
    assert {r.name.split("-")[0] for r in runs} == {"seed0", "seed1"}
    assert {r.parent.name.rsplit("-", 1)[1] for r in runs} == {"polar_vel", "cart_vel"}


def test_a_glob_of_a_group_runs_the_options_it_matches(tmp_path, capsys):
    """Hydra's glob() sweep syntax: expanded from the group's options (it needs Hydra's config
    loader otherwise, and failed as 'ConfigLoader is not set'); a glob of no option, or of a key
    that is no group, is one line."""
    args = ["-m", "dynamics=glob(cart_*)", "n_jobs=1", *TINY]
    assert main(["train", *args, f"hydra.sweep.dir={tmp_path}"]) == 0
    ran = {r.parent.name.rsplit("-", 1)[1] for r in _run_dirs(tmp_path)}
    assert ran == {"cart_vel", "cart_acc"}
    capsys.readouterr()
    for bad, words in (("dynamics=glob(nope*)", "matches no dynamics option"),
                       ("seed=glob(*)", "glob() picks options of a config group")):  # fmt: skip
        assert main(["train", "-m", bad, *TINY]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and words in err


def test_seeds_run_in_parallel_directories(tmp_path):
    assert main(["train", "seeds=2", "n_jobs=2", f"out_root={tmp_path}", *TINY]) == 0
    assert sorted(p.name.split("-")[0] for p in _run_dirs(tmp_path)) == ["seed0", "seed1"]


def test_seed_list_form(tmp_path):
    assert main(["train", "seed=3,5", f"out_root={tmp_path}", *TINY]) == 0
    assert sorted(p.name.split("-")[0] for p in _run_dirs(tmp_path)) == ["seed3", "seed5"]


def test_config_dir_adds_a_users_presets(tmp_path):
    mine = tmp_path / "conf" / "scenario"
    mine.mkdir(parents=True)
    (mine / "ring8.yaml").write_text(
        "# @package _global_\ndefaults:\n  - circle@scenario\n  - _self_\n"
        "scenario:\n  name: ring8\n  n_agents: 8\n  radius: 4.0\n"
    )
    args = ["--config-dir", str(tmp_path / "conf"), "scenario=ring8", f"out_root={tmp_path}"]
    assert main(["train", *args, *[a for a in TINY if not a.startswith("scenario")]]) == 0
    (run,) = _run_dirs(tmp_path / "ring8")
    assert "n_agents: 8" in (run / "config.yaml").read_text()


def test_evaluate_a_run_directory(tmp_path, capsys):
    assert main(["train", f"out_root={tmp_path}", *TINY]) == 0
    run = next(tmp_path.glob("*/*/seed0-*"))
    capsys.readouterr()
    assert main(["evaluate", str(run), "episodes=1", "trajectory=true"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["choices"]["scenario"] == "circle6" and "mean_action" in out
    # the same episodes repeat the training's own final evaluation, sampled actions included
    # (they once drew from torch's unseeded global generator: no two evaluations agreed)
    summary = json.loads((run / "summary.json").read_text())
    assert main(["evaluate", str(run), "episodes=1"]) == 0
    again = json.loads(capsys.readouterr().out)
    for mode in ("sampled", "mean_action"):
        assert again[mode] == out[mode] == summary[mode], mode


def test_library_use_without_hydra(tmp_path):
    cfg = RunConfig(run_dir=str(tmp_path), max_steps=10, eval_episodes=1, progress=False)
    cfg.ppo.iterations, cfg.ppo.epochs, cfg.ppo.num_envs = 1, 1, 1
    summary = train(cfg)
    assert summary["choices"]["dynamics"] == "polar_vel"


def test_every_command_runs_torch_with_one_thread_like_train(capsys):
    # `crowdexp evaluate` used to run with all cores' threads (~4x slower on a shared 2-core box)
    import torch

    torch.set_num_threads(2)
    args = ["evaluate", "policy=orca", "scenario=circle6", "max_steps=3", "episodes=1"]
    assert main(args) == 0
    assert torch.get_num_threads() == 1


def test_every_command_is_one_record_and_its_entry_point_exists():
    import importlib

    from crowdexp.cli import COMMANDS, NAMES, OPTIONS, top_help

    assert len({c.name for c in COMMANDS}) == len(COMMANDS)
    for c in COMMANDS:
        assert callable(getattr(importlib.import_module(c.module), c.function)), c.name
        assert c.options is None or dataclasses.is_dataclass(c.schema()), c.name
        assert f"  {c.name} " in top_help()  # the command list comes from the records
    assert set(NAMES) == {c.name.split()[0] for c in COMMANDS}
    assert set(OPTIONS) == {c.name for c in COMMANDS} - {"train"}  # train's help: Hydra's


def test_a_preset_with_a_yaml_syntax_error_is_one_line_naming_the_file(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    conf = tmp_path / "my_conf" / "scenario"
    conf.mkdir(parents=True)
    (conf / "ring8.yaml").write_text("# @package _global_\ndefaults:\n  - circle@scenario\n"
                                     "  - _self_\nscenario:\n  n_agents: [8\n")  # fmt: skip
    code = main(["train", "--config-dir", str(tmp_path / "my_conf"), *TINY, "scenario=ring8"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "unexpected" not in err
    assert "ring8.yaml" in err and "line" in err


def test_a_hydra_launcher_choice_is_taken_and_a_wrong_one_refused(tmp_path, capsys):
    """hydra/launcher=basic (any installed launcher) replaces the default joblib launcher, whose
    n_jobs binding goes with it; an unknown launcher is one line before anything runs."""
    assert main(["train", "-m", "seed=0,1", "hydra/launcher=basic", "--cfg", "job"]) == 0
    args = ["-m", "seed=0,1", "hydra/launcher=basic", *TINY, f"hydra.sweep.dir={tmp_path}"]
    assert main(["train", *args]) == 0
    assert sorted(p.name.split("-")[0] for p in _run_dirs(tmp_path)) == ["seed0", "seed1"]
    capsys.readouterr()
    assert main(["train", "-m", "seed=0,1", "hydra/launcher=nope", *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "hydra/launcher/nope" in err


def _counting(monkeypatch) -> dict:
    """Counters of Hydra's compositions (its config loader, a private class: counted here only),
    of the compose API crowdexp calls, and of conversions into a RunConfig."""
    import collections

    import hydra
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    import crowdexp.compose
    import crowdexp.config

    counts = collections.Counter()

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)

        return wrapper

    load = ConfigLoaderImpl.load_configuration
    monkeypatch.setattr(ConfigLoaderImpl, "load_configuration", counted("hydra", load))
    monkeypatch.setattr(hydra, "compose", counted("compose_api", hydra.compose))
    convert = counted("converted", crowdexp.config.run_config_from_dict)
    monkeypatch.setattr(crowdexp.config, "run_config_from_dict", convert)
    monkeypatch.setattr(crowdexp.compose, "run_config_from_dict", convert)
    return counts


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_job_is_composed_once_by_crowdexp_and_never_converted_again(jobs, tmp_path, monkeypatch):
    """Issue 39: the precheck composes each job once (Hydra's compose API) and converts it once
    into a validated RunConfig; Hydra's config of the job is not converted again (the run
    directory's resolvers and the task reuse the precheck's RunConfig). The rest is Hydra's own:
    hydra.main composes twice (for its mode, then the run or the sweep), and in a multirun the
    basic sweeper (checking the batch) and the launcher compose each job once more. Measured
    before: 3 conversions for one run, 8 for two jobs."""
    counts = _counting(monkeypatch)
    multirun = ["-m", "seed=0,1", "n_jobs=1"] if jobs == 2 else []  # n_jobs=1: in this process
    assert main(["train", *multirun, f"out_root={tmp_path}", *TINY]) == 0
    assert len(_run_dirs(tmp_path)) == jobs
    assert counts["compose_api"] == jobs  # the precheck's: every job, before Hydra writes
    assert counts["converted"] == jobs  # the precheck's alone
    hydra_own = 2 + (2 * jobs if jobs > 1 else 0)
    assert 0 < counts["hydra"] - counts["compose_api"] <= hydra_own


def test_a_precheck_run_config_serves_only_a_job_of_the_same_values():
    """A job whose values differ from every checked one (a user sweeper's job, a preset edited
    while a multirun runs) gets its own RunConfig, not a checked one of other values."""
    from crowdexp.commands.train import TrainCall
    from crowdexp.compose import compose, plain_values

    call = TrainCall()
    plain = plain_values(compose(TINY))
    checked = call.checked(plain)
    assert call.run_config(plain_values(compose(TINY))) == (checked, True)
    for other in ({**plain, "seed": 7}, {**plain, "reward": {**plain["reward"], "c_e": 2.0}}):
        run, validated = call.run_config(other)
        assert run is not checked and not validated
    assert call.run_config({**plain, "seed": 7})[0].seed == 7
