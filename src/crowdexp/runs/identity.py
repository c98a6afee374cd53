"""A run's identity: what it trains (:func:`fingerprint`), where it lives (:func:`run_directory`)
and the keys that say only how it runs (:data:`RUNTIME_KEYS`) or may grow when it is resumed
(:data:`EXTENDABLE_KEYS`). Resume, the sweep's study record and the study presets' tables all
name a run by these."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from crowdexp.config import RunConfig, flat

# keys that say how a run runs, not what it trains: they change neither its result nor its
# directory, and a resumed run may change them (ppo.iterations: a larger value extends it)
RUNTIME_KEYS = ("resume", "overwrite", "progress", "log_every", "threads", "n_jobs", "device",
                "run_dir", "out_root", "checkpoint_every", "eval_episodes", "seeds")  # fmt: skip
EXTENDABLE_KEYS = ("ppo.iterations",)


def fingerprint(cfg: RunConfig) -> str:
    """8 hex digits naming what a run trains: every key but the seed, :data:`RUNTIME_KEYS` and
    :data:`EXTENDABLE_KEYS`. Two configs with the same fingerprint and seed train the same run."""
    skip = {"seed", *RUNTIME_KEYS, *EXTENDABLE_KEYS}
    kept = {k: v for k, v in flat(cfg).items() if k not in skip}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_directory(cfg: RunConfig) -> Path:
    """Where a run lives: ``run_dir`` if set, else
    ``<out_root>/<scenario>/<perception>-<frame>-<dynamics>/seed<k>-<fingerprint>``, so a run of
    another config never lands in the directory of this one."""
    if cfg.run_dir:
        return Path(cfg.run_dir)
    return Path(cfg.out_root) / cfg.label() / f"seed{cfg.seed}-{fingerprint(cfg)}"
