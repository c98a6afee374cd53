"""Reading and checking the files of a run directory, with one-line errors naming the file.

A run directory holds ``config.yaml``, ``checkpoint.pt``, ``metrics.csv``, ``summary.json`` and
``trajectory.npz`` (see :mod:`crowdexp.train`). Files written here go through a temporary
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

from crowdexp.errors import ConfigError, first_lines

CHECKPOINT_KEYS = ("model", "optimizer", "iteration", "elapsed")
TRAJECTORY_KEYS = ("pos", "done")


def first_line(e: BaseException) -> str:
    return first_lines(e)[:200]


# ------------------------------------------------------------------------------- checkpoint
def load_checkpoint(path: Path, device) -> dict:
    """A checkpoint of :func:`crowdexp.train._save_checkpoint`; ConfigError if it is not."""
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
    from crowdexp.config import flat, run_config_from_dict

    path = run_dir / "config.yaml"
    plain = _read_yaml(path)
    try:
        cfg = run_config_from_dict(plain)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    missing = sorted(set(flat(cfg)) - set(_flat(plain)))
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ConfigError(
            f"{path} is incomplete: no {', '.join(missing[:3])}{more} (truncated?); retrain the run"
        )
    try:
        cfg.validate()
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return cfg


def saved_iterations(run_dir: Path) -> int:
    """Iterations trained in ``run_dir`` so far (from its checkpoint; 0 without one)."""
    path = run_dir / "checkpoint.pt"
    return int(load_checkpoint(path, "cpu")["iteration"]) if path.is_file() else 0


def holds_results(run_dir: Path) -> bool:
    """Whether a run directory holds anything a retrain would lose."""
    return any((run_dir / f).exists() for f in ("checkpoint.pt", "metrics.csv", "summary.json"))


def check_run_dir(cfg, run_dir: Path) -> None:
    """Before anything is written: the run directory can be created, and the run that lives
    there (if any) is this one.

    - A directory holding a run of another config is not reused: ConfigError naming the
      differing keys (only how it runs, :data:`crowdexp.config.RUNTIME_KEYS`, may differ),
      unless ``overwrite=true`` (an explicit retrain in that place).
    - ``resume=true`` continues the run; a larger ``ppo.iterations`` extends it, a smaller one
      than it has trained is refused.
    - ``resume=false`` where a run of this config has results is refused unless
      ``overwrite=true`` (retrain from scratch).
    """
    from omegaconf import OmegaConf

    from crowdexp.config import EXTENDABLE_KEYS, RUNTIME_KEYS
    from crowdexp.validation import check_writable_dir

    check_writable_dir("run_dir" if cfg.run_dir else "out_root", run_dir)
    saved = run_dir / "config.yaml"
    if not saved.is_file() or not holds_results(run_dir):
        return
    old = _flat(_read_yaml(saved))
    new = _flat(OmegaConf.to_container(OmegaConf.structured(cfg)))
    keys = sorted(set(old) | set(new))
    free = {*RUNTIME_KEYS, *EXTENDABLE_KEYS}
    diff = [k for k in keys if k not in free and old.get(k) != new.get(k)]
    if diff and not cfg.overwrite:
        shown = ", ".join(f"{k}={new.get(k)!r} (saved: {old.get(k)!r})" for k in diff[:3])
        more = f" and {len(diff) - 3} more keys" if len(diff) > 3 else ""
        raise ConfigError(
            f"{run_dir} holds a run of another config: {shown}{more}; allowed: the saved "
            "values, another directory (hydra.run.dir=... or run_dir=...), or overwrite=true"
        )
    if not cfg.resume:
        if cfg.overwrite:
            return
        raise ConfigError(
            f"{run_dir} already holds this run ({saved_iterations(run_dir)} iterations trained); "
            "allowed: resume=true to continue or extend it (a larger ppo.iterations), "
            "overwrite=true to retrain it, or another directory"
        )
    done = saved_iterations(run_dir)
    if cfg.ppo.iterations < done:
        raise ConfigError(
            f"resume=true: ppo.iterations={cfg.ppo.iterations} is fewer than the "
            f"{done} iterations {run_dir} has trained; allowed: ppo.iterations >= {done}"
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
