"""Typed configs below the command line: ``crowdexp.config.with_values`` derives what composing
override text at the edge (``crowdexp.compose.compose_run``) gives, for single values, for every
run of every study preset and for the sweep's trials of every (dynamics, frame) pair."""

import dataclasses

import optuna
import pytest
from omegaconf import OmegaConf

from crowdexp.commands.run import best_settings, read_study
from crowdexp.commands.sweep import pair_bases, parse
from crowdexp.compose import compose_run, settings
from crowdexp.config import RunConfig, Setting, values_of, with_values
from crowdexp.errors import ConfigError
from crowdexp.experiments.study import RUN_PROGRESS, expand, load_preset, preset_names
from crowdexp.experiments.sweep.worker import Worker, trial_overrides
from crowdexp.runs.evaluate import in_other_scenario
from crowdexp.sim.scenarios import preset

TRAIN_PRESETS = [p for p in preset_names() if load_preset(p).get("kind", "train") == "train"]


def same(a: RunConfig, b: RunConfig) -> None:
    """Equal field by field, and of the same types (0.0 is not 0 in a fingerprint)."""
    assert dataclasses.asdict(a) == dataclasses.asdict(b)
    assert repr(dataclasses.asdict(a)) == repr(dataclasses.asdict(b))


# ------------------------------------------------------------------------------- with_values
@pytest.mark.parametrize(
    "overrides",
    [
        ["ppo.lr=3e-4", "model.common_layers=[64,64]", "dynamics=cart_vel"],
        ["scenario=circle6"],  # the preset's 4 environments
        ["scenario=circle6", "ppo.num_envs=1"],
        ["scenario.name=circle6"],  # a new name: its reference count too
        ["scenario.n_agents=20", "scenario=crossway50"],  # groups first, then keys
        ["reward=energy", "reward.c_c=0", "scenario=crowd1000", "perception=rays"],
        ["perception=hybrid", "perception.n_rays=9", "ppo=reference", "reward.c_e=2"],
        ["progress=yes", "seed=4", "frame=absolute", "model=deepsets", "ppo.max_grad_norm=.inf"],
        ["scenario=circle", "scenario.radius=4", "reward.c_e=1"],
    ],
)
def test_with_values_is_what_composing_the_same_overrides_gives(overrides):
    typed = with_values(RunConfig(), values_of(settings(overrides)))
    same(typed, compose_run(overrides))


def test_with_values_leaves_its_config_alone_and_takes_config_nodes():
    base = RunConfig()
    before = dataclasses.asdict(base)
    cfg = with_values(base, {"scenario": preset("circle6"), "ppo.lr": 1e-3})
    assert dataclasses.asdict(base) == before
    assert cfg.scenario == preset("circle6") and cfg.ppo.num_envs == 4 and cfg.ppo.lr == 1e-3
    # a number given is kept; the same scenario name keeps the environments of the config
    assert with_values(cfg, {"scenario.n_agents": 5}).ppo.num_envs == 4
    one = with_values(base, {"ppo.num_envs": 1})
    assert with_values(one, {"scenario.radius": 5.0}).ppo.num_envs == 1
    assert with_values(one, {"scenario": "crossway50"}).ppo.num_envs == 1  # a new name: its own
    assert with_values(base, {"reward.c_e": 2}).reward.c_e == 2.0
    assert isinstance(with_values(base, {"reward.c_e": 2}).reward.c_e, float)


@pytest.mark.parametrize(
    "values, words",
    [
        ({"ppo.lrr": 1}, ["ppo.lrr", "allowed keys", "lr"]),
        ({"ppo.lr": -1}, ["ppo.lr", "allowed"]),
        ({"ppo.lr": "abc"}, ["ppo.lr", "not a number"]),
        ({"scenario": "nowhere"}, ["scenario", "circle12", "allowed values"]),
        ({"scenario.radius": 4.0, "scenario": "crossway50"}, ["scenario.radius", "allowed keys"]),
        ({"seed.x": 1}, ["seed.x", "no sub-keys"]),
        ({"model.common_layers": 64}, ["model.common_layers", "not a list"]),
        ({"model.common_layers": [0]}, ["model.common_layers", "refused"]),
        ({"perception.kind": "rays"}, ["perception"]),
        ({"dynamics": 3}, ["dynamics", "allowed values"]),
        ({"scenario.n_agents": 10**6, "scenario.world_half": 1}, ["scenario"]),
    ],
)
def test_bad_values_are_one_line_naming_the_key(values, words):
    with pytest.raises(ConfigError) as e:
        with_values(RunConfig(), values)
    assert "\n" not in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_settings_keep_the_spelling_and_read_values_as_the_command_line():
    got = settings(["ppo.lr=1e-3", "+dynamics=cart_vel", "model.common_layers=[64,64]",
                    "run_dir=null", "reward.c_c=.inf"])  # fmt: skip
    assert [s.override() for s in got] == ["ppo.lr=1e-3", "dynamics=cart_vel",
                                           "model.common_layers=[64,64]", "run_dir=null",
                                           "reward.c_c=.inf"]  # fmt: skip
    assert values_of(got) == {"ppo.lr": 1e-3, "dynamics": "cart_vel", "model.common_layers":
                              [64, 64], "run_dir": None, "reward.c_c": float("inf")}  # fmt: skip
    assert Setting.of("model.common_layers", [32, 32]).override() == "model.common_layers=[32,32]"
    assert Setting.of("ppo.norm_adv", False).override() == "ppo.norm_adv=false"
    for bad in ("ppo.lr=1,2", "~ppo.lr", "ppo.lr"):
        with pytest.raises(ConfigError, match="ppo.lr"):
            settings([bad])


# -------------------------------------------------------------------------------- evaluate
def test_a_run_is_evaluated_in_its_own_scenario_changed_or_in_a_named_one():
    trained = compose_run(["scenario=circle6", "scenario.radius=2.5", "ppo.num_envs=3"])
    bigger = in_other_scenario(trained, {"scenario.n_agents": 9, "max_steps": 50})
    assert (bigger.scenario.n_agents, bigger.scenario.radius, bigger.max_steps) == (9, 2.5, 50)
    assert bigger.ppo.num_envs == 3 and bigger.perception == trained.perception
    named = in_other_scenario(trained, {"scenario": "circle6"})  # the preset, its environments
    assert named.scenario == preset("circle6") and named.ppo.num_envs == 4
    assert named.max_steps == trained.max_steps
    with pytest.raises(ConfigError, match="'ppo.lr' cannot change; allowed keys: scenario"):
        in_other_scenario(trained, {"ppo.lr": 1e-3})


# ----------------------------------------------------------------------------- study presets
@pytest.fixture
def sweep_dir(tmp_path):
    """Best hyperparameters of two pairs: one file of before typed values, one with them."""
    best = tmp_path / "sweep" / "best"
    best.mkdir(parents=True)
    old = {"overrides": ["ppo.lr=0.00123", "model.activation=relu", "ppo.gamma=0.95",
                         "model.common_layers=[128,128]", "ppo.epochs=17"]}  # fmt: skip
    OmegaConf.save(OmegaConf.create(old), best / "polar_vel-egocentric.yaml")
    new = {"overrides": ["ppo.lr=0.0003", "model.proprio_layers=[32,32]"],
           "values": {"ppo.lr": 0.0003, "model.proprio_layers": [32, 32]}}  # fmt: skip
    OmegaConf.save(OmegaConf.create(new), best / "cart_vel-absolute.yaml")
    return tmp_path / "sweep"


def test_a_best_file_reads_the_same_from_values_or_from_overrides(sweep_dir):
    record = OmegaConf.to_container(OmegaConf.load(sweep_dir / "best" / "cart_vel-absolute.yaml"))
    typed = values_of(best_settings(record))
    assert typed == values_of(best_settings({"overrides": record["overrides"]}))
    assert [s.override() for s in best_settings(record)] == record["overrides"]


# a tuned preset refuses the pairs without a best file: the fixture's sweep has polar_vel's
CASES = [(name, ["dynamics=polar_vel"] if load_preset(name).get("tuned") else [])
         for name in TRAIN_PRESETS] + [
    ("all_scenarios", ["scenario=circle6", "dynamics=polar_vel,cart_vel", "ppo.num_envs=1",
                       "ppo.gamma=0.9"]),
    ("collision", ["reward.c_c=[0.0,0.07]", "scenario.n_agents=8", "max_steps=50"]),
    ("study_small", ["scenario=circle6", "ppo.lr=0.002", "frame=egocentric,absolute"]),
]  # fmt: skip


@pytest.mark.slow  # composes every grid cell of every preset with Hydra (~250 configs)
@pytest.mark.parametrize("name, args", CASES, ids=[f"{n} {' '.join(a)}" for n, a in CASES])
def test_every_preset_run_is_what_its_overrides_compose_to(name, args, sweep_dir, tmp_path):
    """The typed route (read_study + expand: with_values of a base composed once) gives every
    run the config that composing its overrides on the command line gives (the old route)."""
    preset = load_preset(name)
    study = read_study(preset, name, args, hparams=str(sweep_dir))
    study = dataclasses.replace(study, run=(RUN_PROGRESS, *study.run))
    runs = expand(study, out_root=tmp_path / "out")
    assert runs and len({r.name for r in runs}) == len(runs)
    composed = {}
    for r in runs:
        *cell, seed = r.overrides
        assert seed == f"seed={r.cfg.seed}"
        if tuple(cell) not in composed:
            composed[tuple(cell)] = compose_run(list(cell))
        old = composed[tuple(cell)]  # what RunSpec.config() composed, before
        old = dataclasses.replace(old, seed=r.cfg.seed, run_dir=r.run_dir, resume=True, seeds=1)
        same(r.config(), old)
    pairs = {f"{r.cfg.dynamics.kind}-{r.cfg.frame.kind}" for r in runs}
    if "polar_vel-egocentric" in pairs:  # the sweep's values reached that pair's runs
        polar = next(r for r in runs if r.cfg.dynamics.kind == "polar_vel"
                     and r.cfg.frame.kind == "egocentric")  # fmt: skip
        assert polar.cfg.model.activation == "relu" and polar.overrides[0] == "ppo.lr=0.00123"


# ------------------------------------------------------------------------------------- sweep
SWEEPS = [
    [],
    ["preset=circle12_r4_egocentric", "pairs=all"],
    ["space.lr=[1e-5,1e-3]", "space.activation=tanh", "ppo.epochs=3", "scenario=circle6",
     "max_steps=20", "reward.c_c=0.5", "~space.ent_coef",
     "+space.vf_coef={key:ppo.vf_coef,kind:float,low:0.1,high:1.0}"],
]  # fmt: skip
POINT = {"lr": 3e-4, "one_minus_gamma": 0.01, "gae_lambda": 0.9, "clip_coef": 0.1,
         "target_kl": 0.02, "ent_coef": 0.0, "epochs": 17, "activation": "leaky_relu",
         "proprio_layers": "32x32x32", "neighbour_layers": "128x128", "common_layers": "64x64",
         "vf_coef": 0.5}  # fmt: skip


@pytest.mark.slow  # composes 3 points of 12 pairs with Hydra
@pytest.mark.parametrize("args", SWEEPS, ids=[" ".join(a) or "spec" for a in SWEEPS])
def test_every_pair_trial_is_what_its_overrides_compose_to(args, tmp_path):
    """A trial's config, with_values(pair base, Space.hparams(...)), is what composing the
    trial's overrides gives (the old route: each trial composed by the worker), at a corner of
    the space, at the reference point and at a point inside, for every (dynamics, frame)
    pair."""
    opts, space, rest = parse([*args, f"dir={tmp_path}"])
    worker = Worker(opts.settings(rest), space, pair_bases(opts.pair_list(), space, rest))
    assert len(worker.bases) == 12
    for pair in opts.pair_list():
        points = [space.corner(), worker.reference_point(pair),
                  {k: v for k, v in POINT.items() if k in space.searched}]  # fmt: skip
        for point in points:
            params = space.suggest(optuna.trial.FixedTrial(point))
            typed = with_values(worker.bases[pair], space.hparams(params))
            old = compose_run(trial_overrides(pair, rest, space.hparams_text(params)))
            same(typed, old)
