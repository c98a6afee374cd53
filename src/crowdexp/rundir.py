"""Reading and checking the files of a run directory, with one-line errors naming the file.

A run directory holds ``config.yaml``, ``checkpoint.pt``, ``metrics.csv``, ``summary.json`` and
``trajectory.npz`` (see :mod:`crowdexp.rl.train`). Files written here go through a temporary
file and ``os.replace``, so a kill never leaves half a file; files read here that are damaged
(truncated, empty, garbage) or that do not fit each other give a
:class:`~crowdexp.errors.ConfigError` that names the file and what is wrong.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from crowdexp.errors import ConfigError

# the keys a resumed run may change: how it runs, not what it trains
RESUME_FREE = ("resume", "progress", "log_every", "threads", "n_jobs", "device", "run_dir",
               "out_root", "checkpoint_every", "eval_episodes", "seeds",
               "ppo.iterations")  # fmt: skip
CHECKPOINT_KEYS = ("model", "optimizer", "iteration", "elapsed")
TRAJECTORY_KEYS = ("pos", "done")


def first_line(e: BaseException) -> str:
    lines = [x.strip() for x in str(e).splitlines() if x.strip()]
    return " ".join(lines[:2])[:200] if lines else type(e).__name__


# ------------------------------------------------------------------------------- checkpoint
def load_checkpoint(path: Path, device) -> dict:
    """A checkpoint of :func:`crowdexp.rl.train._save_checkpoint`; ConfigError if it is not."""
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated, empty, not a torch file
        raise ConfigError(
            f"{path} cannot be read ({type(e).__name__}: {first_line(e)}): it is truncated or "
            "not a checkpoint; retrain the run (resume=false)"
        ) from None
    if not isinstance(ckpt, dict) or not set(CHECKPOINT_KEYS) <= set(ckpt):
        keys = ", ".join(CHECKPOINT_KEYS)
        raise ConfigError(f"{path} is not a crowdexp checkpoint (needs keys {keys})")
    return ckpt


def load_state(module, state: dict, path: Path) -> None:
    """``module.load_state_dict(state)``; ConfigError when the checkpoint does not fit it."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise ConfigError(
            f"{path} does not match {path.parent / 'config.yaml'} (perception, model or scenario "
            f"differ: {first_line(e)[:120]})"
        ) from None


# ----------------------------------------------------------------------------------- config
def _flat(tree, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _read_yaml(path: Path) -> dict:
    from omegaconf import DictConfig, OmegaConf

    try:
        raw = OmegaConf.load(path)
    except Exception as e:  # noqa: BLE001 - any YAML or I/O problem
        raise ConfigError(f"{path} cannot be read ({first_line(e)})") from None
    if not isinstance(raw, DictConfig):
        raise ConfigError(f"{path} is not a run config (a YAML mapping)")
    return OmegaConf.to_container(raw)


def load_run_config(run_dir: Path):
    """The RunConfig saved in ``run_dir/config.yaml``: complete (no key may fall back to a
    default), typed and validated; ConfigError naming the file otherwise."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from crowdexp.config import RunConfig

    path = run_dir / "config.yaml"
    plain = _read_yaml(path)
    expected = _flat(OmegaConf.to_container(OmegaConf.structured(RunConfig)))
    missing = sorted(set(expected) - set(_flat(plain)))
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ConfigError(
            f"{path} is incomplete: no {', '.join(missing[:3])}{more} (truncated?); retrain the run"
        )
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(RunConfig), plain))
    except OmegaConfBaseException as e:
        raise ConfigError(f"{path}: {first_line(e)}") from None
    try:
        cfg.validate()
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return cfg


def check_run_dir(cfg, run_dir: Path) -> None:
    """Before anything is written: the run directory can be created, and a resumed run's saved
    config matches this one (except :data:`RESUME_FREE` keys)."""
    from omegaconf import OmegaConf

    from crowdexp.validation import check_writable_dir

    check_writable_dir("run_dir" if cfg.run_dir else "out_root", run_dir)
    saved = run_dir / "config.yaml"
    if not (cfg.resume and saved.is_file()):
        return
    old = _flat(_read_yaml(saved))
    new = _flat(OmegaConf.to_container(OmegaConf.structured(cfg)))
    keys = sorted(set(old) | set(new))
    diff = [k for k in keys if k not in RESUME_FREE and old.get(k) != new.get(k)]
    if diff:
        shown = ", ".join(f"{k}={new.get(k)!r} (saved: {old.get(k)!r})" for k in diff[:3])
        more = f" and {len(diff) - 3} more keys" if len(diff) > 3 else ""
        raise ConfigError(
            f"resume=true: {shown}{more} differ from {saved}; allowed: the saved values "
            "(or resume=false to retrain, or another run_dir)"
        )


# -------------------------------------------------------------------------- other files
def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` through a temporary file: a kill never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def load_npz(path: Path, keys: tuple[str, ...] = TRAJECTORY_KEYS) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (checked to hold ``keys``); ConfigError if damaged."""
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as e:  # noqa: BLE001 - truncated zip, CRC error, not an npz
        raise ConfigError(
            f"{path} cannot be read ({type(e).__name__}: {first_line(e)}); rebuild it with "
            "rebuild=true"
        ) from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ConfigError(f"{path} lacks {', '.join(missing)}; rebuild it with rebuild=true")
    return arrays


def read_summary(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(
            f"{path} cannot be read ({first_line(e)}); resume=false retrains"
        ) from None
    if not isinstance(value, dict):
        raise ConfigError(f"{path} is not a run summary (a JSON object); resume=false retrains")
    return value
