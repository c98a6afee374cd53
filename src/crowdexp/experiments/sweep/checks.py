"""What a sweep command line asks for, checked before anything is written: its pairs
(:func:`parse_pairs`), its run overrides (:func:`check_run_overrides`: none of the keys the sweep
sets itself) and one trial's composed config (:func:`check_trial`). The command line itself
(options, ``space.<name>...`` and ``pruner.<param>=`` arguments) is read by
:mod:`crowdexp.commands.sweep`.
"""

from __future__ import annotations

import fnmatch

from crowdexp.errors import ConfigError, check_choice
from crowdexp.experiments.sweep import pruning
from crowdexp.experiments.sweep.space import FORBIDDEN, Space
from crowdexp.experiments.sweep.storage import every_pair
from crowdexp.experiments.sweep.worker import trial_overrides


# ----------------------------------------------------------------------------------------- pairs
def parse_pairs(items: list[str] | str) -> list[tuple[str, str]]:
    """``["polar_vel:egocentric", "cart_vel:*"]`` (or the comma string) -> [(dynamics, frame),
    ...] in a fixed order; empty or ``all``: every pair."""
    from crowdexp.registry import options

    every = every_pair()
    if isinstance(items, str):
        items = [items]
    items = [s.strip() for item in items for s in str(item).split(",") if s.strip()]
    if items in ([], ["all"]):
        return every
    chosen = []
    for item in items:
        if item.count(":") != 1:
            raise ConfigError(
                f"pairs item {item!r} is not dynamics:frame; allowed: e.g. polar_vel:egocentric, "
                "cart_vel:*, or all"
            )
        d, f = item.split(":")
        if d != "*":
            check_choice("pairs dynamics", d, options("dynamics"))
        if f != "*":
            check_choice("pairs frame", f, options("frame"))
        chosen += [p for p in every if fnmatch.fnmatch(p[0], d) and fnmatch.fnmatch(p[1], f)]
    return [p for p in every if p in chosen]


def check_run_overrides(overrides: list[str]) -> list[str]:
    """Run overrides the sweep passes on: none of the keys it sets itself, Hydra's grammar."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        if key.split(".")[0] in FORBIDDEN:
            raise ConfigError(
                f"{o}: the sweep sets {key} itself; allowed: {FORBIDDEN[key.split('.')[0]]}"
            )
        try:
            parser.parse_override(o)
        except HydraException as e:
            first = " ".join(str(e).split())[:200]
            raise ConfigError(f"override {o!r}: {first}; allowed: Hydra's key=value") from None
    return list(overrides)


def check_trial(pair: tuple[str, str], space: Space, overrides: list[str], pruner: str,
                pruner_params: dict[str, int]) -> None:  # fmt: skip
    """Compose and validate one trial's config (of ``pair``, at a corner of the space, with the
    run overrides), so that a bad run override, space entry or pruner option (e.g. a
    ``min_resource`` above ``ppo.iterations``) fails here, in one line, before anything is
    written."""
    import optuna

    from crowdexp.compose import compose, to_run_config

    probe = space.hparams(space.suggest(optuna.trial.FixedTrial(space.corner())))
    try:
        cfg = to_run_config(compose(trial_overrides(pair, overrides, probe)))
    except ConfigError as e:
        # the run overrides alone (and the pinned keys): their own error, else the space's
        to_run_config(compose(trial_overrides(pair, overrides, list(space.pinned))))
        raise ConfigError(f"search space (space={space.source}): {e}") from None
    pruning.resolved(pruner, pruner_params, cfg.ppo.iterations)  # e.g. min_resource
