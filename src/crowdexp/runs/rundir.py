"""Reading and checking the files of a run directory, with one-line errors naming the file.

A run directory holds ``config.yaml``, ``checkpoint.pt``, ``metrics.csv``, ``summary.json`` and
``trajectory.npz`` (see :mod:`crowdexp.runs.train`). Files written here go through a temporary
file and ``os.replace`` (:mod:`crowdexp.fileio`), so a kill never leaves half a file; files
read here that are damaged (truncated, empty, garbage) or that do not fit each other give a
:class:`~crowdexp.errors.ConfigError` that names the file and what is wrong.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from crowdexp import fileio
from crowdexp.errors import ConfigError, first_lines

CHECKPOINT_KEYS = ("model", "optimizer", "iteration", "elapsed")
TRAJECTORY_KEYS = ("pos", "done")


def first_line(e: BaseException) -> str:
    return first_lines(e)[:200]


# ------------------------------------------------------------------------------- checkpoint
def load_checkpoint(path: Path, device) -> dict:
    """A checkpoint of :func:`crowdexp.runs.train._save_checkpoint`; ConfigError if it is not."""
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
    it, elapsed = ckpt["iteration"], ckpt["elapsed"]
    if isinstance(it, bool) or not isinstance(it, int) or it < 0:
        raise ConfigError(f"{path} is damaged: iteration={it!r} is not an integer >= 0")
    if not _finite_number(elapsed) or elapsed < 0:
        raise ConfigError(f"{path} is damaged: elapsed={elapsed!r} is not a finite time >= 0")
    cpu = ckpt.get("cpu_elapsed")
    if cpu is not None and (not _finite_number(cpu) or cpu < 0):
        raise ConfigError(f"{path} is damaged: cpu_elapsed={cpu!r} is not a finite time >= 0")
    for part in ("model", "optimizer"):
        if not isinstance(ckpt[part], dict):
            raise ConfigError(f"{path} is damaged: {part} is not a state dict")
    bad = [k for k, v in ckpt["model"].items() if not torch.is_tensor(v)]
    if bad:
        raise ConfigError(f"{path} is damaged: model entry {bad[0]!r} is not a tensor")
    nonfinite = [k for k, v in ckpt["model"].items() if v.is_floating_point() and not
                 bool(torch.isfinite(v).all())]  # fmt: skip
    if nonfinite:
        raise ConfigError(f"{path} is damaged: model entry {nonfinite[0]!r} is not finite")
    return ckpt


def _finite_number(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)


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
    return any((run_dir / f).exists() for f in RESULT_FILES)


RESULT_FILES = ("checkpoint.pt", "metrics.csv", "summary.json")
# what a run (or Hydra, or a sweep trial) writes into its directory before its config.yaml
SCAFFOLD = frozenset({".hydra", ".lock", "train.log", "overrides.yaml", "tb"})
RUN_CONFIG_KEYS = ("scenario", "perception", "dynamics", "ppo", "seed")


HYDRA_FILES = frozenset({"config.yaml", "hydra.yaml", "overrides.yaml"})


def _hydra_output(path: Path) -> bool:
    """Whether ``path`` is Hydra's output subdirectory (``.hydra/``, or the one a preset's
    ``hydra.output_subdir`` names): a folder of Hydra's three files, ``hydra.yaml`` among them."""
    try:
        names = set(os.listdir(path)) if path.is_dir() and not path.is_symlink() else set()
    except OSError:
        return False
    return "hydra.yaml" in names and names <= HYDRA_FILES


def check_own_dir(key: str, run_dir: Path) -> None:
    """A run writes only into a new or empty directory, or into a run directory: one holding a
    crowdexp ``config.yaml``, or only what a run writes before it (:data:`SCAFFOLD`, ``*.tmp``,
    Hydra's output subdirectory wherever ``hydra.output_subdir`` puts it).

    Anything else (a folder of the user's own files, results without their ``config.yaml``) is
    refused even with ``overwrite=true``: a retrain deletes ``metrics.csv``, ``checkpoint.pt``,
    ``summary.json``, and those may not be a run's.
    """
    if not run_dir.is_dir():
        return  # check_writable_dir has named a file; a new directory is fine
    try:
        entries = sorted(os.listdir(run_dir))
    except OSError as e:
        raise ConfigError(f"{key}={str(run_dir)!r} cannot be listed ({e.strerror})") from None
    if (run_dir / "config.yaml").is_file():
        plain = _read_yaml(run_dir / "config.yaml")
        if all(k in plain for k in RUN_CONFIG_KEYS):
            return
        raise ConfigError(
            f"{key}={str(run_dir)!r} holds a config.yaml that is not a crowdexp run's (no "
            f"{', '.join(k for k in RUN_CONFIG_KEYS if k not in plain)}); allowed: a new or "
            "empty directory, or a run directory"
        )
    foreign = [e for e in entries if e not in SCAFFOLD and not e.endswith(".tmp")
               and not _hydra_output(run_dir / e)]  # fmt: skip
    if not foreign:
        return
    results = [e for e in foreign if e in RESULT_FILES]
    why = (
        f"holds {', '.join(results)} but no config.yaml (a run whose config.yaml is gone "
        "cannot be checked, resumed or retrained)"
        if results
        else f"is not empty and not a run directory (holds {', '.join(foreign[:3])}"
        + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        + ")"
    )
    raise ConfigError(
        f"{key}={str(run_dir)!r} {why}; allowed: a new or empty directory, or a run directory "
        "(with its config.yaml); nothing was written"
    )


# -------------------------------------------------------------------------- run identity
def run_identity(cfg) -> dict:
    """What a checkpoint stores of its run, to be checked on resume: the fingerprint, the seed
    and every key that the fingerprint covers (flat ``{"ppo.lr": ...}``)."""
    from crowdexp.config import flat
    from crowdexp.runs.identity import EXTENDABLE_KEYS, RUNTIME_KEYS, fingerprint

    skip = {*RUNTIME_KEYS, *EXTENDABLE_KEYS}
    config = {k: v for k, v in flat(cfg).items() if k not in skip}
    return {"fingerprint": fingerprint(cfg), "seed": cfg.seed, "config": config}


def check_identity(cfg, ckpt: dict, path: Path, resuming: bool = True) -> None:
    """A resumed run is the run its checkpoint was trained as: the stored fingerprint, seed and
    config agree with ``cfg`` (ConfigError naming the differing keys otherwise). With
    ``resuming=False`` (evaluate, render, validate, export: ``cfg`` is the run's
    ``config.yaml``) a disagreement means the run's files do not belong together, and the error
    says so.

    Checkpoints written before the identity was stored (no ``identity`` key) are accepted: their
    run is checked against ``config.yaml`` only (:func:`check_run_dir`); the first checkpoint
    the resumed run writes stores it.
    """
    stored = ckpt.get("identity")
    if stored is None:
        return
    mine = run_identity(cfg)
    if not isinstance(stored, dict) or not isinstance(stored.get("config"), dict):
        raise ConfigError(f"{path} has a damaged identity record; retrain the run (resume=false)")
    old, new = stored["config"], mine["config"]
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if stored.get("seed") != cfg.seed:
        diff.insert(0, "seed")
        old, new = {**old, "seed": stored.get("seed")}, {**new, "seed": cfg.seed}
    if diff:
        shown = ", ".join(f"{k}={new.get(k)!r} (trained: {old.get(k)!r})" for k in diff[:3])
        more = f" and {len(diff) - 3} more keys" if len(diff) > 3 else ""
        if not resuming:
            raise ConfigError(_not_together(path, f"{shown}{more}"))
        raise ConfigError(
            f"resume=true: {path} was trained as another run: {shown}{more}; allowed: the "
            "trained values, or overwrite=true to retrain"
        )
    if stored.get("fingerprint") != mine["fingerprint"]:
        if not resuming:
            raise ConfigError(_not_together(
                path, f"run {mine['fingerprint']!r} (trained: {stored.get('fingerprint')!r})"
            ))  # fmt: skip
        raise ConfigError(
            f"resume=true: {path} was trained as run {stored.get('fingerprint')!r}, this config "
            f"is {mine['fingerprint']!r}; allowed: the trained config, or overwrite=true"
        )


def _not_together(path: Path, shown: str) -> str:
    return (
        f"{path.parent / 'config.yaml'} and {path} disagree: config.yaml says {shown}; the run's "
        "files do not belong together (restore its config.yaml, or retrain the run)"
    )


def check_run_dir(cfg, run_dir: Path) -> None:
    """Before anything is written: the run directory can be created, and the run that lives
    there (if any) is this one.

    - A directory holding a run of another config is not reused: ConfigError naming the
      differing keys (only how it runs, :data:`crowdexp.runs.identity.RUNTIME_KEYS`, may differ),
      unless ``overwrite=true`` (an explicit retrain in that place).
    - ``resume=true`` continues the run; a larger ``ppo.iterations`` extends it, a smaller one
      than it has trained is refused.
    - ``resume=false`` where a run of this config has results is refused unless
      ``overwrite=true`` (retrain from scratch).
    """
    from omegaconf import OmegaConf

    from crowdexp.paths import check_writable_dir
    from crowdexp.runs.identity import EXTENDABLE_KEYS, RUNTIME_KEYS

    key = "run_dir" if cfg.run_dir else "out_root"
    check_writable_dir(key, run_dir)
    check_own_dir(key, run_dir)
    saved = run_dir / "config.yaml"
    if not saved.is_file() or not holds_results(run_dir):
        return
    old = _flat(read_config_dict(saved))  # damage is named as such, not as another config
    if cfg.resume and not cfg.overwrite:
        load_run_config(run_dir)  # a run resumes only from a complete, valid config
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
    ckpt_path = run_dir / "checkpoint.pt"
    done = 0
    if ckpt_path.is_file():
        ckpt = load_checkpoint(ckpt_path, "cpu")
        check_identity(cfg, ckpt, ckpt_path)
        done = int(ckpt["iteration"])
    if cfg.ppo.iterations < done:
        raise ConfigError(
            f"resume=true: ppo.iterations={cfg.ppo.iterations} is fewer than the "
            f"{done} iterations {run_dir} has trained; allowed: ppo.iterations >= {done}"
        )


# -------------------------------------------------------------------------- other files
def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` through a temporary file (:func:`crowdexp.fileio.save_npz`): a
    kill never leaves half a file, a failed write is one line naming the file."""
    fileio.save_npz(path, arrays)


def load_npz(path: Path, keys: tuple[str, ...] = TRAJECTORY_KEYS) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (checked to hold ``keys``); ConfigError if damaged.

    A trajectory (``pos``, ``done``) is also checked for its shapes (``pos [T+1, N, 2]``,
    ``done [T+1, N]``, ``T >= 0``) and for finite positions.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as e:  # noqa: BLE001 - truncated zip, CRC error, not an npz
        raise ConfigError(
            f"{path} cannot be read ({type(e).__name__}: {first_line(e)}); rebuild it with "
            "rebuild=true"
        ) from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ConfigError(f"{path} lacks {', '.join(missing)}; rebuild it with rebuild=true")
    if "pos" in keys:
        pos, done = arrays["pos"], arrays.get("done")
        why = None
        if pos.ndim != 3 or pos.shape[-1] != 2 or pos.shape[0] < 1 or pos.shape[1] < 1:
            why = f"pos has shape {list(pos.shape)}, not [T+1, N, 2]"
        elif not np.issubdtype(pos.dtype, np.floating) or not np.isfinite(pos).all():
            why = "pos is not finite"
        elif done is not None and done.shape != pos.shape[:2]:
            why = f"done has shape {list(done.shape)}, not {list(pos.shape[:2])} (of pos)"
        if why:
            raise ConfigError(f"{path} is damaged: {why}; rebuild it with rebuild=true")
    return arrays


SUMMARY_MODES = ("sampled", "mean_action")


def read_summary(path: Path) -> dict:
    """A run's ``summary.json``: a JSON object with ``iterations`` (an integer >= 0) and the
    evaluation of each action mode (numbers or null); ConfigError naming the damage."""
    retrain = "resume=true finishes the run again, resume=false retrains"
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path} cannot be read ({first_line(e)}); {retrain}") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{path} is not a run summary (a JSON object); {retrain}")
    it = value.get("iterations")
    if isinstance(it, bool) or not isinstance(it, int) or it < 0:
        raise ConfigError(f"{path} is damaged: iterations={it!r} is not an integer >= 0")
    for mode in SUMMARY_MODES:
        section = value.get(mode)
        if not isinstance(section, dict):
            raise ConfigError(f"{path} is damaged: {mode} is not an object of metrics")
        for k, v in section.items():
            if v is not None and not _finite_number(v):
                raise ConfigError(f"{path} is damaged: {mode}.{k}={v!r} is not a number")
    return value


# ------------------------------------------------------------------------------- metrics
METRICS_FINITE = ("iteration", "samples", "reward")  # never NaN in a run's own rows


def read_metrics_rows(path: Path, drop_torn_tail: bool = False) -> tuple[list[str], list[dict]]:
    """``(header, rows)`` of a run's ``metrics.csv``, checked: a header with ``iteration``,
    every row with the header's fields, numbers (``nan`` or empty allowed, except in
    :data:`METRICS_FINITE`), iterations 0, 1, 2, ... in order. An empty file has no rows.

    ``drop_torn_tail``: a damaged last row (a write cut by a kill, or anything appended) is
    dropped with a note instead of refused (a resumed run cuts its rows from the checkpoint's
    iteration on anyway). ConfigError naming the file, the row and the damage otherwise.
    """
    try:
        with path.open(newline="") as f:
            table = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ConfigError(f"{path} cannot be read ({first_line(e)})") from None
    if not table:
        return [], []
    header, body = table[0], table[1:]
    if "iteration" not in header or len(set(header)) != len(header):
        raise ConfigError(f"{path} is damaged: its header is not a metrics header ({_cut(header)})")
    rows = []
    for k, values in enumerate(body):
        why = _row_damage(header, values, len(rows))
        if why and drop_torn_tail and k == len(body) - 1:
            import sys

            print(f"note: {path}: dropped its damaged last row ({why})", file=sys.stderr)
            break
        if why:
            raise ConfigError(
                f"{path} is damaged: row {k + 2} {why}; delete the row (or the run) to go on"
            )
        rows.append(dict(zip(header, values, strict=True)))
    return header, rows


def _cut(values: list[str]) -> str:
    text = ",".join(values)
    return text if len(text) <= 60 else text[:57] + "..."


def _row_damage(header: list[str], values: list[str], index: int) -> str | None:
    if len(values) != len(header):
        return f"has {len(values)} fields, the header {len(header)} ({_cut(values)})"
    for name, text in zip(header, values, strict=True):
        if text.strip() == "" and name not in METRICS_FINITE:
            continue
        try:
            x = float(text)
        except ValueError:
            return f"has {name}={text[:40]!r}, not a number"
        if name in METRICS_FINITE and not math.isfinite(x):
            return f"has {name}={text!r}, not a finite number"
    it = float(values[header.index("iteration")])
    if it != index:
        return f"has iteration={values[header.index('iteration')]!r}; expected {index} (in order)"
    return None


def read_metrics(path: Path):
    """A run's ``metrics.csv`` as a pandas DataFrame (numbers), checked by
    :func:`read_metrics_rows`; an empty frame for a file without rows."""
    import pandas as pd

    header, rows = read_metrics_rows(path)
    frame = pd.DataFrame(rows, columns=header)
    return frame.apply(pd.to_numeric, errors="coerce") if len(frame) else frame


# -------------------------------------------------------------------------------- config
def read_config_dict(path: Path) -> dict:
    """A run's ``config.yaml`` as plain nested values, leniently (runs of older versions named
    some options differently), but checked for damage: a YAML mapping of a run (it has
    :data:`RUN_CONFIG_KEYS`) whose ``seed`` and ``scenario.n_agents`` are integers and whose
    ``reward`` and ``ppo`` values are numbers, booleans, text or lists."""
    plain = _read_yaml(path)
    missing = [k for k in RUN_CONFIG_KEYS if k not in plain]
    if missing:
        raise ConfigError(f"{path} is not a run config (no {', '.join(missing)}): damaged?")
    checks = [("seed", plain.get("seed"))]
    scenario = plain.get("scenario")
    if isinstance(scenario, dict):
        checks.append(("scenario.n_agents", scenario.get("n_agents")))
    for key, v in checks:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{path} is damaged: {key}={v!r} is not an integer")
    for group in ("scenario", "perception", "reward", "ppo", "model"):
        section = plain.get(group)
        if not isinstance(section, dict):
            raise ConfigError(f"{path} is damaged: {group} is not a mapping")
        for k, v in section.items():
            if isinstance(v, float) and math.isnan(v):
                raise ConfigError(f"{path} is damaged: {group}.{k}=nan")
            if group in ("reward", "ppo") and k != "kind" and isinstance(v, str):
                try:
                    float(v)
                except ValueError:
                    raise ConfigError(
                        f"{path} is damaged: {group}.{k}={v!r} is not a number"
                    ) from None
    return plain
