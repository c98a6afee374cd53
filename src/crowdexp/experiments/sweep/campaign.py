"""A sweep as a campaign: its trials committed as tables, and a fresh storage rebuilt from them.

A long sweep (SPEC 9.1 at the real budget: 1000 iterations a trial) outlives any one machine. With
``results=<dir>`` (``crowdexp sweep results=results/sweep_circle12_r4``) every worker rewrites,
after each trial it ends, three small files from the storage alone:

- ``<results>/trials.csv``: every trial of every study of the sweep, one row each: pair, trial
  number, state, objective, the searched parameters (``param.<name>``), the trial's overrides
  (``hparams``), the objective's standard error, energy and success over its window, the
  iterations it trained (and where a pruned one stopped), CPU seconds, and the final evaluation on
  unseen seeds in both action modes (``eval_sampled_*``, ``eval_mean_*``). No machine paths:
  ``run_dir`` is relative to the sweep directory, hosts and pids are left out;
- ``<results>/intermediate.parquet``: each trial's reported running objective per iteration
  (pair, trial, step, value), what the median pruner compares a new trial with;
- ``<results>/studies.json``: each study's record (run overrides, search space, pruner) that every
  worker must match.

On a fresh machine (no storage, or a storage whose studies are empty) :func:`restore` rebuilds each
study from those files before any worker starts: every trial is added back with its number, state,
parameters, value, attributes and intermediate values (Optuna's ``add_trial``), so a finished
trial is never trained again, the pruner compares with the same history, and TPE samples from the
same trials. A trial that was RUNNING when the tables were written (in flight at a stop) comes
back as FAIL ``died``: it takes no slot, so it is trained again from the start.

``enqueue=reference`` (:func:`enqueue_reference`) puts the reference hyperparameters (the
composed config's values of the searched keys) first in every empty study, so trial 0 of every pair
is the fixed-hyperparameter baseline.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import math
from pathlib import Path
from typing import Any

from crowdexp.errors import ConfigError
from crowdexp.experiments.sweep.space import Space
from crowdexp.experiments.sweep.storage import study_name
from crowdexp.fileio import atomic_open, translate, write_parquet, write_text

TRIALS = "trials.csv"
INTERMEDIATE = "intermediate.parquet"
STUDIES = "studies.json"
REFERENCE = "reference"  # the user attribute ``enqueued`` of the reference trial

# user attributes exported and restored (numbers), in column order after the parameters
NUMBERS = ("reward_se", "energy", "energy_se", "success_rate", "success_rate_se", "window",
           "iterations", "pruned_at", "train_time_s", "train_cpu_s", "trial_cpu_s")  # fmt: skip
EVAL_METRICS = ("reward", "energy", "energy_lower_bound", "success_rate", "contacts_per_agent")
EVAL_MODES = {"sampled": "sampled", "mean": "mean_action"}  # column prefix -> summary key
EVALS = tuple(f"eval_{m}_{k}" for m in EVAL_MODES for k in EVAL_METRICS)
TEXTS = ("fail_kind", "enqueued")


def eval_attrs(summary: dict) -> dict[str, float | None]:
    """A run's final evaluation (``summary.json``) as the trial attributes of :data:`EVALS`."""
    out = {}
    for prefix, mode in EVAL_MODES.items():
        metrics = summary.get(mode) or {}
        for k in EVAL_METRICS:
            v = metrics.get(k)
            out[f"eval_{prefix}_{k}"] = float(v) if v is not None and math.isfinite(v) else None
    return out


# ------------------------------------------------------------------------------------- reference
def enqueue_reference(study, point: dict[str, Any]) -> bool:
    """Enqueue ``point`` (parameter values) as the reference trial unless one is finished,
    running or waiting; True if enqueued. Called before any worker asks, so in an empty study the
    reference is trial 0."""
    from optuna.trial import TrialState

    alive = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
    for t in study.get_trials(deepcopy=False, states=alive):
        if t.user_attrs.get("enqueued") == REFERENCE:
            return False
    study.enqueue_trial(point, user_attrs={"enqueued": REFERENCE}, skip_if_exists=False)
    return True


# ---------------------------------------------------------------------------------------- export
@contextlib.contextmanager
def _locked(sweep_dir: Path):
    """One writer of the results at a time (workers of this host; on many hosts, one writer)."""
    lock = sweep_dir / "results.lock"
    with translate(lock, "locking"):
        sweep_dir.mkdir(parents=True, exist_ok=True)
        f = lock.open("w")  # an empty file to flock (fileio exemption: not data)
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def trial_row(pair: tuple[str, str], t, sweep_dir: Path) -> dict[str, Any]:
    """One row of ``trials.csv``: a trial as data, without machine paths."""
    a = t.user_attrs
    row: dict[str, Any] = {"pair": f"{pair[0]}-{pair[1]}", "dynamics": pair[0], "frame": pair[1],
                           "trial": t.number, "state": t.state.name, "reward": t.value}  # fmt: skip
    row.update({f"param.{k}": v for k, v in sorted(t.params.items())})
    row.update({k: a.get(k) for k in (*NUMBERS, *EVALS, *TEXTS)})
    row["hparams"] = " ".join(a.get("hparams", []))
    run_dir = a.get("run_dir")
    if run_dir:
        with contextlib.suppress(ValueError):
            run_dir = str(Path(run_dir).relative_to(sweep_dir))
    row["run_dir"] = run_dir if run_dir and not Path(run_dir).is_absolute() else None
    return row


def save(storage, name: str, pairs: list[tuple[str, str]], results: Path, sweep_dir: Path) -> int:
    """Write ``trials.csv``, ``intermediate.parquet`` and ``studies.json`` of the sweep ``name``
    under ``results`` from ``storage`` (atomically, one writer at a time); returns the trials."""
    import optuna
    import pandas as pd

    with _locked(sweep_dir):
        names = set(optuna.get_all_study_names(storage))
        rows, steps, records = [], [], {}
        for pair in pairs:
            sname = study_name(name, pair)
            if sname not in names:
                continue
            study = optuna.load_study(study_name=sname, storage=storage)
            records[f"{pair[0]}-{pair[1]}"] = study.user_attrs.get("sweep")
            for t in study.get_trials(deepcopy=False):
                if t.state.name == "WAITING":
                    continue  # enqueued, not started: enqueued again on restore
                rows.append(trial_row(pair, t, sweep_dir))
                steps += [(f"{pair[0]}-{pair[1]}", t.number, int(s), float(v))
                          for s, v in sorted(t.intermediate_values.items())]  # fmt: skip
        results.mkdir(parents=True, exist_ok=True)
        columns = ["pair", "dynamics", "frame", "trial", "state", "reward"]
        columns += sorted({k for r in rows for k in r if k.startswith("param.")})
        columns += [*NUMBERS, *EVALS, *TEXTS, "hparams", "run_dir"]

        with atomic_open(results / TRIALS, "w", newline="") as f:
            w = csv.DictWriter(f, columns, lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
        table = pd.DataFrame(steps, columns=["pair", "trial", "step", "value"])
        table = table.astype({"trial": "int32", "step": "int32", "value": "float64"})
        write_parquet(results / INTERMEDIATE, table, index=False, compression="zstd")
        write_text(results / STUDIES, json.dumps(records, indent=1, sort_keys=True) + "\n")
        return len(rows)


# --------------------------------------------------------------------------------------- restore
def _number(text: str) -> int | float | None:
    """A number of ``trials.csv`` as written: an int stays an int (iterations, window)."""
    if text in ("", None):
        return None
    try:
        return int(text)
    except ValueError:
        return float(text)


def _param(dist, text: str):
    """A parameter value from its CSV text, of the distribution's type."""
    from optuna.distributions import CategoricalDistribution, IntDistribution

    if isinstance(dist, CategoricalDistribution):
        for c in dist.choices:
            if str(c) == text:
                return c
        raise ValueError(f"{text!r} is not one of {list(dist.choices)}")
    if isinstance(dist, IntDistribution):
        return int(float(text))
    return float(text)


def read_trials(results: Path) -> list[dict[str, str]]:
    path = results / TRIALS
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def restore(storage, name: str, pairs: list[tuple[str, str]], results: Path, space: Space,
            record: dict[str, Any], sweep_dir: Path) -> dict[str, int]:  # fmt: skip
    """Rebuild every empty study of ``pairs`` from the committed tables under ``results``;
    returns {pair: trials added}. A trial's ``run_dir`` becomes its place under ``sweep_dir``
    (where it would be: its files are not committed). A study that already has trials is left
    as it is (its storage is the newer record). ``record`` is what this command line would
    store as the study's ``sweep`` attribute: the committed one must equal it, else a one-line
    ConfigError."""
    import optuna
    import pandas as pd
    from optuna.trial import TrialState, create_trial

    rows = read_trials(results)
    if not rows:
        return {}
    records = json.loads((results / STUDIES).read_text()) if (results / STUDIES).exists() else {}
    steps = pd.read_parquet(results / INTERMEDIATE) if (results / INTERMEDIATE).exists() else None
    added: dict[str, int] = {}
    for pair in pairs:
        key = f"{pair[0]}-{pair[1]}"
        mine = sorted((r for r in rows if r["pair"] == key), key=lambda r: int(r["trial"]))
        if not mine:
            continue
        was = records.get(key)
        if was is not None and was != record:
            raise ConfigError(
                f"results={results}: study {key} was run with other settings (overrides, space "
                f"or pruner: {json.dumps(was, sort_keys=True)[:300]}); rerun with the same ones, "
                "or use another results= and name="
            )
        study = optuna.create_study(study_name=study_name(name, pair), storage=storage,
                                    direction="maximize", load_if_exists=True)  # fmt: skip
        if study.get_trials(deepcopy=False):
            continue
        if was is not None:
            study.set_user_attr("sweep", was)
        numbers = [int(r["trial"]) for r in mine]
        if numbers != list(range(len(numbers))):
            raise ConfigError(
                f"{results / TRIALS}: the trials of {key} are not numbered 0..{len(numbers) - 1} "
                "(a row is missing); allowed: the table as crowdexp sweep writes it"
            )
        mine_steps = steps[steps["pair"] == key] if steps is not None else None
        for r in mine:
            state = TrialState[r["state"]]
            attrs: dict[str, Any] = {k: _number(r.get(k, "")) for k in (*NUMBERS, *EVALS)}
            attrs = {k: v for k, v in attrs.items() if v is not None}
            attrs.update({k: r[k] for k in TEXTS if r.get(k)})
            attrs["hparams"] = r["hparams"].split() if r.get("hparams") else []
            attrs["restored_from"] = str(TRIALS)
            if r.get("run_dir"):
                attrs["run_dir"] = str(sweep_dir / r["run_dir"])  # its directory here, if any
            if state in (TrialState.RUNNING, TrialState.WAITING):
                state = TrialState.FAIL  # in flight at a stop: trained again from the start
                attrs.update(fail_kind="died", fail_reason="in flight when the tables were saved")
            params, dists = {}, {}
            for col, text in r.items():
                if col.startswith("param.") and text not in ("", None):
                    pname = col[len("param.") :]
                    if pname not in space.searched:
                        raise ConfigError(
                            f"{results / TRIALS}: {key} trial {r['trial']} has parameter {pname}, "
                            "which this search space does not search; allowed: the same space"
                        )
                    dists[pname] = space.searched[pname]
                    params[pname] = _param(dists[pname], text)
            inter = {}
            if mine_steps is not None and state in (TrialState.COMPLETE, TrialState.PRUNED):
                sel = mine_steps[mine_steps["trial"] == int(r["trial"])]
                inter = {int(s): float(v) for s, v in zip(sel["step"], sel["value"], strict=True)}
            value = _number(r["reward"]) if state == TrialState.COMPLETE else None
            if state == TrialState.PRUNED:
                value = inter[max(inter)] if inter else _number(r["reward"])
            if value is not None:  # what the worker records beside the value
                attrs["reward"] = value
            for k in ("reward", "energy"):  # the sampled evaluation, as export.py reads it
                if f"eval_sampled_{k}" in attrs:
                    attrs[f"eval_{k}"] = attrs[f"eval_sampled_{k}"]
            study.add_trial(create_trial(state=state, value=value, params=params,
                                         distributions=dists, user_attrs=attrs,
                                         intermediate_values=inter))  # fmt: skip
        added[key] = len(mine)
    return added
