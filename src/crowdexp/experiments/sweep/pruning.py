"""Pruning: stopping hopeless trials early (``crowdexp sweep pruner=none|median|hyperband``).

``pruner=none`` (the default) trains every trial to the end, as SPEC section 9.1 specifies; no
intermediate value is reported, so the study and its storage are those of a sweep without this
module. With ``pruner=median`` (:class:`optuna.pruners.MedianPruner`) or ``pruner=hyperband``
(:class:`optuna.pruners.HyperbandPruner`) every trial reports, after each training iteration,
the objective's running value (:class:`Reporter`: the mean episode reward over the last
``ceil(0.05 x ppo.iterations)`` iterations so far, so its last report is the objective itself)
at step = iterations done (1, 2, ...), and stops when the pruner says so: the trial ends as
PRUNED and takes its slot of the cap, as Optuna counts it.

Options, ``pruner.<param>=<value>`` (Optuna's names and defaults):

- median: ``n_startup_trials`` (5; no pruning until that many trials are COMPLETE),
  ``n_warmup_steps`` (0; no pruning of a trial before that many iterations), ``interval_steps``
  (1), ``n_min_trials`` (1; trials reported at a step needed to compare);
- hyperband: ``min_resource`` (1; iterations before the first rung), ``max_resource`` (default
  the trials' ``ppo.iterations``), ``reduction_factor`` (3), ``bootstrap_count`` (0).
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from typing import Any

from crowdexp.errors import ConfigError, check_choice
from crowdexp.params import Int

KINDS = ("none", "median", "hyperband")
# pruner -> {param: (rule, default)}; None: the trials' ppo.iterations
PARAMS: dict[str, dict[str, tuple[Any, int | None]]] = {
    "none": {},
    "median": {
        "n_startup_trials": (Int(ge=0, le=1_000_000), 5),
        "n_warmup_steps": (Int(ge=0, le=10_000_000), 0),
        "interval_steps": (Int(ge=1, le=10_000_000), 1),
        "n_min_trials": (Int(ge=1, le=1_000_000), 1),
    },
    "hyperband": {
        "min_resource": (Int(ge=1, le=10_000_000), 1),
        "max_resource": (Int(ge=1, le=10_000_000), None),
        "reduction_factor": (Int(ge=2, le=1000), 3),
        "bootstrap_count": (Int(ge=0, le=1_000_000), 0),
    },
}


def allowed(kind: str) -> str:
    """The options of pruner ``kind``, for a message."""
    names = ", ".join(f"pruner.{p}" for p in PARAMS[kind])
    return f"with pruner={kind}: {names or 'none (pick pruner=median or hyperband)'}"


def check_params(kind: str, params: dict[str, Any]) -> None:
    """One-line ConfigError unless ``params`` are options of pruner ``kind`` in range."""
    check_choice("pruner", kind, KINDS)
    for name, value in params.items():
        if name not in PARAMS[kind]:
            owner = next((k for k in KINDS if name in PARAMS[k]), None)
            what = f"an option of pruner={owner}" if owner else "not a pruner option"
            raise ConfigError(f"pruner.{name} is {what}; allowed {allowed(kind)}")
        PARAMS[kind][name][0].check(f"pruner.{name}", value)
    low, high = params.get("min_resource"), params.get("max_resource")
    if low is not None and high is not None and low > high:
        raise ConfigError(
            f"pruner.min_resource={low} is above pruner.max_resource={high}; allowed: "
            "min_resource <= max_resource"
        )


def resolved(kind: str, params: dict[str, Any], iterations: int) -> dict[str, int]:
    """Every parameter of pruner ``kind``: ``params``, else its default (max_resource: the
    trials' ``ppo.iterations``)."""
    out = {}
    for name, (_, default) in PARAMS[kind].items():
        out[name] = params.get(name, iterations if default is None else default)
    check_params(kind, out)
    return out


def make_pruner(kind: str, params: dict[str, Any], iterations: int):
    """The Optuna pruner of ``kind`` (:class:`optuna.pruners.NopPruner` for ``none``)."""
    import optuna

    p = resolved(kind, params, iterations)
    if kind == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=p["n_startup_trials"], n_warmup_steps=p["n_warmup_steps"],
            interval_steps=p["interval_steps"], n_min_trials=p["n_min_trials"],
        )  # fmt: skip
    if kind == "hyperband":
        return optuna.pruners.HyperbandPruner(**p)
    return optuna.pruners.NopPruner()


class Reporter:
    """``train``'s ``on_iteration`` hook of a trial: reports the objective's running value.

    After iteration ``done`` it reports the mean episode reward over the last ``rows`` iterations
    so far (non-finite rewards left out, as in the objective) at step ``done``, and raises
    :class:`optuna.TrialPruned` when the study's pruner says so, before the last of the
    ``iterations`` (a trial trained in full completes). ``last`` is the last report.
    """

    def __init__(self, trial, rows: int, iterations: int):
        self.trial, self.rewards, self.iterations = trial, deque(maxlen=rows), iterations
        self.last: tuple[int, float] | None = None

    def replay(self, metrics, iterations: int) -> None:
        """Report again the first ``iterations`` rows of a resumed run's ``metrics`` (a CSV
        path), as the stopped trial reported them, without asking the pruner: the trial's
        intermediate values are then those of a trial that was never stopped."""
        from crowdexp.runs.rundir import read_metrics_rows

        if iterations <= 0:
            return
        _, rows = read_metrics_rows(metrics, drop_torn_tail=True)  # checked: 0, 1, 2, ...
        for row in rows[:iterations]:
            self._report(int(row["iteration"]) + 1, row)

    def _report(self, done: int, row: dict) -> float | None:
        self.rewards.append(float(row.get("reward", math.nan)))
        finite = [r for r in self.rewards if math.isfinite(r)]
        if not finite:
            return None
        value = statistics.fmean(finite)
        self.trial.report(value, step=done)
        self.last = (done, value)
        return value

    def __call__(self, done: int, row: dict) -> None:
        import optuna

        value = self._report(done, row)
        if value is None:
            return
        if done < self.iterations and self.trial.should_prune():
            raise optuna.TrialPruned(f"pruned after iteration {done} (running reward {value:.4g})")
