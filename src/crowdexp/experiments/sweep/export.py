"""The results of a sweep, exported from its storage alone (so any host can export).

``<dir>/top5.csv``: the best 5 COMPLETE trials of every study (reward, its standard error,
energy, success, evaluation, parameters, overrides, run directory), pairs in the registry's
order. ``<dir>/trials.csv``: every trial of every study (state, objective, the iteration a
pruned trial stopped at, CPU seconds, parameters), what a sweep cost and what pruning saved.
``<dir>/best/<dynamics>-<frame>.yaml``: the best trial's hyperparameters, as typed values
(``values``: ``{ppo.lr: 0.0003, model.common_layers: [64, 64], ...}``) and as the overrides that
set them (``overrides``, to read); the study presets (``crowdexp run``) read them through
:func:`read_best` (files of before ``values`` have only ``overrides``). A campaign's best file
(:mod:`crowdexp.experiments.sweep.campaign_report`) also says ``reference: true`` when its best
trial is the reference hyperparameters (:func:`reference_pairs`).
"""

from __future__ import annotations

import csv
from pathlib import Path

from crowdexp.experiments.sweep.storage import every_pair, study_name
from crowdexp.fileio import atomic_open, write_yaml

TOP = 5  # rows per pair in top5.csv


TRIAL_ATTRS = ("reward_se", "energy", "energy_se", "success_rate", "iterations", "pruned_at",
               "train_time_s", "train_cpu_s", "trial_cpu_s", "fail_kind")  # fmt: skip


def export(storage, sweep_dir: Path, sweep_name: str) -> tuple[Path, list[Path]]:
    """Write ``top5.csv``, ``trials.csv`` and ``best/<dynamics>-<frame>.yaml`` under
    ``sweep_dir`` for every study of the sweep ``sweep_name`` in ``storage`` (an Optuna storage);
    returns the path of ``top5.csv`` and the ``best/`` files written."""
    import optuna
    from optuna.trial import TrialState

    names = set(optuna.get_all_study_names(storage))
    rows, every, best_files = [], [], []
    for pair in every_pair():
        name = study_name(sweep_name, pair)
        if name not in names:
            continue
        study = optuna.load_study(study_name=name, storage=storage)
        for t in study.get_trials(deepcopy=False):
            row = {"pair": f"{pair[0]}-{pair[1]}", "trial": t.number, "state": t.state.name,
                   "reward": t.value}  # fmt: skip
            row.update({k: t.user_attrs.get(k) for k in TRIAL_ATTRS})
            row.update({f"param.{k}": v for k, v in sorted(t.params.items())})
            every.append(row)
        done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        done = sorted(done, key=lambda t: (-t.value, t.number))
        for rank, t in enumerate(done[:TOP], 1):
            a = t.user_attrs
            row = {"pair": f"{pair[0]}-{pair[1]}", "dynamics": pair[0], "frame": pair[1],
                   "rank": rank, "trial": t.number, "reward": t.value}  # fmt: skip
            for k in ("reward_se", "energy", "energy_se", "success_rate", "eval_reward",
                      "eval_energy", "train_time_s", "train_cpu_s", "trial_cpu_s"):  # fmt: skip
                row[k] = a.get(k)
            row.update({f"param.{k}": v for k, v in sorted(t.params.items())})
            row["hparams"] = " ".join(a.get("hparams", []))
            row["run_dir"] = a.get("run_dir")
            rows.append(row)
        if done:
            best = done[0]
            path = sweep_dir / "best" / f"{pair[0]}-{pair[1]}.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            record = {"study": name, "trial": best.number, "reward": best.value,
                      "energy": best.user_attrs.get("energy"), "params": dict(best.params),
                      "overrides": list(best.user_attrs.get("hparams", []))}  # fmt: skip
            if "values" in best.user_attrs:  # trials of before typed values have none
                record["values"] = dict(best.user_attrs["values"])
            write_yaml(path, record)
            best_files.append(path)
    table = sweep_dir / "top5.csv"
    _write_csv(table, rows, ["pair", "rank", "trial", "reward"])
    _write_csv(sweep_dir / "trials.csv", every, ["pair", "trial", "state", "reward"])
    return table, best_files


def _write_csv(path: Path, rows: list[dict], empty: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    with atomic_open(path, "w", newline="") as f:
        w = csv.DictWriter(f, columns or empty)
        w.writeheader()
        w.writerows(rows)


def read_best(sweep_dir: Path) -> dict[str, dict]:
    """The best hyperparameters of every pair of a sweep directory: ``'<dynamics>-<frame>'`` ->
    the record of ``best/<dynamics>-<frame>.yaml`` (plain values: ``values`` where the file has
    them, ``overrides``); empty without ``best/``."""
    from omegaconf import OmegaConf

    files = sorted((Path(sweep_dir) / "best").glob("*.yaml"))
    return {p.stem: OmegaConf.to_container(OmegaConf.load(p)) or {} for p in files}


def reference_pairs(records: dict[str, dict]) -> set[str]:
    """The pairs (``'<dynamics>-<frame>'``) of ``records`` (:func:`read_best`) whose best file
    says ``reference: true``: their best trial is the reference hyperparameters, so a run with
    "the best" is a run with the reference ones."""
    return {pair for pair, r in records.items()
            if isinstance(r, dict) and r.get("reference") is True}  # fmt: skip
