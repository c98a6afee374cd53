"""The one plotting layer every figure of the package is drawn on.

- :func:`style`: the seaborn style of the paper's figures (``whitegrid``, ``notebook`` context).
- :func:`figure`: a ``matplotlib.figure.Figure`` with an Agg canvas (no pyplot, no global state).
- :func:`save` / :func:`save_file`: written through :func:`crowdexp.viz.files.save_figure`
  (stamp-free, the same figure gives the same bytes; through a temporary file). The resolution
  is always an explicit argument: each figure family keeps its own (:data:`PAPER_DPI` for the
  study's paper figures and the sweep reports, 100 for the study's many-panel figures, ...), so
  that no committed figure changes a byte.
- :data:`LABELS`, :data:`METRIC_LABELS`: the axis labels of the metrics; :data:`ORDER` and
  :func:`order`: the registry order of the design choices' values.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from crowdexp.registry import options
from crowdexp.viz.files import save_figure

PAPER_DPI = 120  # the paper-style figures (crowdexp figures) and the sweep reports

# the registered options of each design choice, in registration order
ORDER = {key: list(options(key)) for key in ("perception", "frame", "dynamics")}
# axis labels of the paper-style figures and the sweep reports (with units)
LABELS = {
    "reward": "episode reward",
    "energy": "energy per agent (J/kg)",
    "success_rate": "success rate (fraction arrived)",
    "contacts_per_agent": "contacts per agent per episode",
    "mean_speed": "mean speed (m/s)",
    "iteration": "PPO iteration (one episode per environment)",
    "reward.c_e": "comfort-speed exponent $c_e$",
    "reward.c_c": "collision penalty $c_c$ (per contact)",
}
# axis labels of the study's figures (crowdexp.analysis.figures.study_figures)
METRIC_LABELS = {
    "efficiency": "energy / straight-line bound",
    "success_rate": "success rate",
    "contacts_per_agent": "contacts per agent",
    "energy": "energy [J/kg]",
    "reward": "episode reward",
    "mean_speed": "mean speed [m/s]",
    "path_length": "path length [m]",
    "time_to_goal": "time to goal [s]",
}


@contextmanager
def style(font_scale: float = 0.9) -> Iterator[None]:
    """seaborn's ``whitegrid`` style in the ``notebook`` context scaled by ``font_scale``."""
    import seaborn as sns

    with sns.axes_style("whitegrid"), sns.plotting_context("notebook", font_scale=font_scale):
        yield


def figure(size: tuple[float, float], layout: str | None = "constrained") -> Figure:
    """A figure of ``size`` inches on an Agg canvas (``layout=None``: no layout engine)."""
    fig = Figure(figsize=size, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_file(fig: Figure, path: str | Path, *, dpi: int) -> Path:
    """``fig`` written to ``path`` (format from its suffix) at ``dpi``; returns the path."""
    return save_figure(fig, path, dpi=dpi)


def save(fig: Figure, out: Path, name: str, *, dpi: int, pdf: bool = False) -> list[Path]:
    """``out/<name>.png`` (and ``out/<name>.pdf`` with ``pdf``) at ``dpi``; the paths written."""
    paths = [out / f"{name}.png"] + ([out / f"{name}.pdf"] if pdf else [])
    for p in paths:
        save_file(fig, p, dpi=dpi)
    return paths


def order(values: pd.Series, key: str) -> list[str]:
    """Registry order of the values present (unknown names last, sorted)."""
    present = set(values.dropna())
    known = [v for v in ORDER.get(key, []) if v in present]
    return known + sorted(present - set(known))
