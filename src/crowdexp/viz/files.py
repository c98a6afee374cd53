"""Figure files written deterministically: the same figure gives the same bytes.

Matplotlib stamps its version into every file (PNG ``Software``, PDF ``Creator`` and
``Producer``, SVG ``Creator``), the time into PDF (``CreationDate``) and SVG (``Date``) files,
and a random salt into SVG element ids. :func:`save_figure` leaves the stamps out and salts SVG
ids with a constant, so a committed picture is rewritten byte for byte when nothing it shows
has changed (``make figures``).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib as mpl

# per file suffix: the metadata keys matplotlib fills in by itself, set to None (= left out)
NO_METADATA = {
    "png": {"Software": None},
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
    "svg": {"Creator": None, "Date": None},
}
SVG_SALT = "crowdexp"


def save_figure(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig(path, **kwargs)`` without version or time stamps (the module docstring);
    the folder is created. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kind = str(kwargs.get("format") or path.suffix.lstrip(".")).lower()
    metadata = {**NO_METADATA.get(kind, {}), **(kwargs.pop("metadata", None) or {})}
    with mpl.rc_context({"svg.hashsalt": SVG_SALT}):
        fig.savefig(path, metadata=metadata or None, **kwargs)
    return path
