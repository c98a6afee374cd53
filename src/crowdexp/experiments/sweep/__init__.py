"""The hyperparameter search of SPEC section 9.1 (``crowdexp sweep``), driving Optuna directly.

One Optuna study per (dynamics, frame) pair, named ``<name>/<dynamics>-<frame>``, each capped at
``trials`` trials (150 by default); every trial trains one run on circle12_r4 with agent
perception and the default reward, and is scored by its mean training episode reward over the
last 5% of iterations. Any number of workers, on one host or many, run the same sweep against
one storage; at the end the best trials are exported from the storage alone.

The code, by concern:

- ``space``: the search space, ``conf/sweep/<space>.yaml`` (default
  ``spec``), and the ``space.<name>=`` options and pinning run overrides that change it;
- ``storage``: storage URLs and the journal file, the studies, liveness
  (heartbeat, dead-trial detection) and which trials take a slot of the cap;
- ``worker``: the worker (the cap with racing workers, one trial, the
  objective), the sweep settings it needs (:class:`SweepSettings`) and its process;
- ``pruning``: ``pruner=none|median|hyperband``, the running objective a
  trial reports after each iteration, PRUNED trials;
- ``export``: ``top5.csv``, ``trials.csv`` and
  ``best/<dynamics>-<frame>.yaml``;
- ``report``: ``crowdexp analyze sweep``, sweeps side by side (the measured
  sweep with and without pruning) and their SPEC 9.1 bars;
- ``checks``: the pairs and one trial's config, checked before anything is written.

The command line (``SweepOptions``, ``sweep_main``) is :mod:`crowdexp.commands.sweep`: it reads
the options, the run overrides and the ``space.*`` options, and composes each pair's config; the
modules here take typed configs (:func:`crowdexp.config.with_values` derives a trial's).
"""

from __future__ import annotations

from crowdexp.experiments.sweep.checks import check_trial, parse_pairs
from crowdexp.experiments.sweep.export import TOP, export, read_best
from crowdexp.experiments.sweep.space import (
    DEFAULT,
    FORBIDDEN,
    Edit,
    Param,
    Space,
    build_space,
    layers,
    load_space,
)
from crowdexp.experiments.sweep.storage import (
    HOST,
    NO_SLOT,
    PID_NS,
    Heartbeat,
    death_reason,
    every_pair,
    fail_dead_trials,
    open_storage,
    process_start,
    storage_label,
    storage_url,
    study_name,
    takes_slot,
)
from crowdexp.experiments.sweep.worker import (
    BASE_OVERRIDES,
    SweepSettings,
    Worker,
    objective_from_metrics,
    trial_overrides,
)

__all__ = [
    "BASE_OVERRIDES", "DEFAULT", "FORBIDDEN", "HOST", "NO_SLOT", "PID_NS",
    "SPACE", "TOP", "Edit", "Heartbeat", "Param", "Space", "SweepSettings",
    "Worker", "build_space", "check_trial", "read_best",
    "death_reason", "every_pair", "export", "fail_dead_trials", "layers", "load_space",
    "objective_from_metrics", "open_storage", "parse_pairs", "process_start", "storage_label",
    "storage_url", "study_name", "takes_slot", "trial_overrides",
]  # fmt: skip


def __getattr__(name: str):
    """``SPACE``: the entries of the default space file (name -> Param), read when first used."""
    if name == "SPACE":
        return load_space(DEFAULT)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
