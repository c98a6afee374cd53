"""What a sweep command line asks for, checked before anything is written: its pairs
(:func:`parse_pairs`) and one trial's config (:func:`check_trial`). The command line itself
(options, run overrides, ``space.<name>...`` and ``pruner.<param>=`` arguments) is read, and
each pair's config composed, by :mod:`crowdexp.commands.sweep`.
"""

from __future__ import annotations

import fnmatch

from crowdexp.config import RunConfig, with_values
from crowdexp.errors import ConfigError, check_choice
from crowdexp.experiments.sweep import pruning
from crowdexp.experiments.sweep.space import Space
from crowdexp.experiments.sweep.storage import every_pair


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


def check_trial(base: RunConfig, space: Space, pruner: str,
                pruner_params: dict[str, int]) -> None:  # fmt: skip
    """One trial's config (``base``: a pair's config but the hyperparameters, at a corner of
    the space) and the pruner's options against it (e.g. a ``min_resource`` above
    ``ppo.iterations``), so that a bad space entry or pruner option fails here, in one line,
    before anything is written."""
    import optuna

    probe = space.hparams(space.suggest(optuna.trial.FixedTrial(space.corner())))
    try:
        cfg = with_values(base, probe)
    except ConfigError as e:
        raise ConfigError(f"search space (space={space.source}): {e}") from None
    pruning.resolved(pruner, pruner_params, cfg.ppo.iterations)  # e.g. min_resource
