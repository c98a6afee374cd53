"""A sweep campaign's report, from its committed ``trials.csv`` alone
(``crowdexp analyze sweep results=results/sweep_circle12_r4 trials=20``).

Writes, beside the tables (:mod:`crowdexp.experiments.sweep.campaign`):

- ``top5.csv``: per pair the 5 best COMPLETE trials by the objective (rank, trial, reward and
  its standard error over the objective's window, energy and its standard error, success, the
  final evaluation in both action modes, whether it is the reference trial, the overrides);
- ``best/<dynamics>-<frame>.yaml``: each finished pair's best trial as Hydra overrides
  (``overrides``), what ``crowdexp run ... hparams=results/sweep_circle12_r4`` trains with. A
  pair gets its file once all its trials are done (the cap), so that the retraining never
  takes a best of a few trials for the sweep's answer; until then its best so far is in
  ``top5.csv`` and ``summary.md``, and a file left from before is removed;
- ``progress.csv``: per pair of the campaign (``studies.json``) the trials done (COMPLETE and
  PRUNED, the slots of the cap), pruned, running, failed, iterations trained, CPU hours spent
  (every finished trial's own process: training and evaluation) and an estimate of the CPU
  hours left (the trials still to do at the mean CPU time of the finished trials so far,
  pruned ones included); a row ``all`` sums them;
- ``figures/top5.png``: the SPEC 9.1 bars, reward and energy of the top-5 trials of every pair
  with their standard errors, the reference trial marked
  (:func:`crowdexp.analysis.figures.campaign_top5_bars`), and ``figures/summary.md``, both
  drawn from the campaign's run table (:func:`crowdexp.analysis.runs.table.from_sweep`).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from crowdexp.experiments.sweep.campaign import TRIALS
from crowdexp.experiments.sweep.export import TOP
from crowdexp.fileio import write_csv, write_text, write_yaml

DONE = ("COMPLETE", "PRUNED")
TOP_COLUMNS = ["pair", "dynamics", "frame", "rank", "trial", "reference", "reward", "reward_se",
               "energy", "energy_se", "success_rate", "iterations", "eval_mean_reward",
               "eval_mean_energy", "eval_mean_energy_lower_bound", "eval_mean_success_rate",
               "eval_sampled_reward", "eval_sampled_energy", "eval_sampled_success_rate",
               "hparams"]  # fmt: skip


def is_campaign(results: Path) -> bool:
    """Whether ``results`` holds a campaign's tables (``trials.csv``) rather than the labelled
    tables of sweeps side by side (``<label>_trials.csv``)."""
    return (results / TRIALS).is_file() and not any(results.glob("*_top5.csv"))


def read(results: Path) -> pd.DataFrame:
    trials = pd.read_csv(results / TRIALS)
    trials["reference"] = trials.get("enqueued", pd.Series(index=trials.index)).eq("reference")
    return trials


def top5(trials: pd.DataFrame) -> pd.DataFrame:
    """The best :data:`TOP` COMPLETE trials of every pair, pairs in the table's order."""
    done = trials[trials["state"] == "COMPLETE"]
    done = done.sort_values(["reward", "trial"], ascending=[False, True], kind="stable")
    parts = []
    for pair in dict.fromkeys(trials["pair"]):
        part = done[done["pair"] == pair].head(TOP).copy()
        part.insert(3, "rank", range(1, len(part) + 1))
        parts.append(part)
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    return table.reindex(columns=TOP_COLUMNS)


def pairs_of(results: Path, trials: pd.DataFrame) -> list[str]:
    """The campaign's pairs: its studies (``studies.json``, written when the sweep starts), then
    any other pair its trials name, in the order of the registry."""
    import json

    from crowdexp.experiments.sweep.campaign import STUDIES
    from crowdexp.experiments.sweep.storage import every_pair

    path = results / STUDIES
    named = set(json.loads(path.read_text())) if path.is_file() else set()
    named |= set(trials["pair"])
    return [f"{d}-{f}" for d, f in every_pair() if f"{d}-{f}" in named]


def progress(trials: pd.DataFrame, cap: int, pairs: list[str] | None = None) -> pd.DataFrame:
    """Per pair (``pairs``, default those of the trials), then ``all``: trials done of ``cap``,
    pruned, running, failed, iterations, CPU hours spent and left (see the module docstring)."""
    finished = trials[trials["state"].isin(DONE)]
    per_trial_s = finished["trial_cpu_s"].mean() if len(finished) else float("nan")
    rows = []
    for pair in pairs or dict.fromkeys(trials["pair"]):
        t = trials[trials["pair"] == pair]
        done = t[t["state"].isin(DONE)]
        fail = t[t["state"] == "FAIL"]
        rows.append({
            "pair": pair, "done": len(done), "of": cap,
            "complete": int((t["state"] == "COMPLETE").sum()),
            "pruned": int((t["state"] == "PRUNED").sum()),
            "running": int((t["state"] == "RUNNING").sum()),
            "failed": int((fail["fail_kind"] != "over_cap").sum()),
            "iterations_trained": int(done["iterations"].sum()),
            "cpu_h": round(done["trial_cpu_s"].sum() / 3600, 2),
            "cpu_h_left": round(max(cap - len(done), 0) * per_trial_s / 3600, 1),
        })  # fmt: skip
    if rows:
        total = {k: sum(r[k] for r in rows) for k in rows[0] if k != "pair"}
        total.update(cpu_h=round(total["cpu_h"], 2), cpu_h_left=round(total["cpu_h_left"], 1))
        rows.append({"pair": "all", **total})
    return pd.DataFrame(rows)


def write_best(top: pd.DataFrame, prog: pd.DataFrame, results: Path) -> list[Path]:
    """``best/<pair>.yaml`` of every pair that has all its trials done (``prog``:
    :func:`progress`) and a COMPLETE one (read by
    :func:`crowdexp.experiments.sweep.export.read_best`); the file of a pair not finished is
    removed."""
    finished = set(prog.loc[prog["done"] >= prog["of"], "pair"])
    for pair in set(prog["pair"]) - finished - {"all"}:
        (results / "best" / f"{pair}.yaml").unlink(missing_ok=True)
    written = []
    for _, r in top[(top["rank"] == 1) & top["pair"].isin(finished)].iterrows():
        path = results / "best" / f"{r['pair']}.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"pair": r["pair"], "trial": int(r["trial"]), "reference": bool(r["reference"]),
                  "reward": float(r["reward"]), "energy": float(r["energy"]),
                  "overrides": str(r["hparams"]).split()}  # fmt: skip
        write_yaml(path, record)
        written.append(path)
    return written


def references(trials: pd.DataFrame) -> set[tuple[str, int]]:
    """``(pair, trial)`` of the trials that ran the reference hyperparameters."""
    ref = trials[trials["reference"]]
    return set(zip(ref["pair"], ref["trial"], strict=True))


def summary_markdown(prog: pd.DataFrame, best: pd.DataFrame, reference: set) -> str:
    """The progress and the best trial of every pair, as markdown (quoted in docs/sweep.md);
    ``best``: :func:`crowdexp.analysis.runs.table.top_trials` of the campaign's run table,
    ``reference``: :func:`references`."""
    head = ["pair", "trials done", "pruned", "running", "CPU h", "CPU h left (est.)",
            "best trial: objective ± se, energy (J/kg)", "reference trial's rank"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in prog.iterrows():
        mine = best[best["pair"] == r["pair"]]
        text, ref = "-", "-"
        if len(mine):
            b = mine.iloc[0]
            se = "" if pd.isna(b["tail_se.reward"]) else f" ± {b['tail_se.reward']:.2f}"
            text = f"#{int(b['trial'])}: {b['tail.reward']:.2f}{se}, {b['tail.energy']:.1f}"
            refs = [k for k, t in zip(mine["rank"], mine["trial"], strict=True)
                    if (r["pair"], t) in reference]  # fmt: skip
            ref = str(int(refs[0])) if refs else f"below {TOP}"
        elif r["pair"] == "all":
            text = ref = ""
        cells = [r["pair"], f"{r['done']}/{r['of']}", r["pruned"], r["running"],
                 f"{r['cpu_h']:.2f}", f"{r['cpu_h_left']:.1f}", text, ref]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def report(results: Path, out: Path, cap: int) -> list[Path]:
    """Every table and figure of the module docstring; returns the paths written."""
    trials = read(results)
    top = top5(trials)
    prog = progress(trials, cap, pairs_of(results, trials))
    write_csv(results / "top5.csv", top, index=False, lineterminator="\n")
    write_csv(results / "progress.csv", prog, index=False, lineterminator="\n")
    written = [results / "top5.csv", results / "progress.csv", *write_best(top, prog, results)]
    from crowdexp.analysis.figures import campaign_top5_bars
    from crowdexp.analysis.runs.table import from_sweep, top_trials

    runs, _ = from_sweep(results)
    best, reference = top_trials(runs), references(trials)
    if len(best):
        written += campaign_top5_bars(runs, reference, out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "summary.md", summary_markdown(prog, best, reference))
    return [*written, out / "summary.md"]
