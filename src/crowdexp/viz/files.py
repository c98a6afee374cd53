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

from crowdexp import fileio

# per file suffix: the metadata keys matplotlib fills in by itself, set to None (= left out)
NO_METADATA = {
    "png": {"Software": None},
    "pdf": {"Creator": None, "Producer": None, "CreationDate": None},
    "svg": {"Creator": None, "Date": None},
}
SVG_SALT = "crowdexp"


def save_figure(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig(path, **kwargs)`` without version or time stamps (the module docstring),
    through a temporary file (:func:`crowdexp.fileio.save_figure`: never half a picture, a
    failed write is one line); the folder is created. Returns the path."""
    path = Path(path)
    kind = str(kwargs.pop("format", None) or path.suffix.lstrip(".")).lower()
    metadata = {**NO_METADATA.get(kind, {}), **(kwargs.pop("metadata", None) or {})}
    with mpl.rc_context({"svg.hashsalt": SVG_SALT}):
        fileio.save_figure(fig, path, format=kind, metadata=metadata or None, **kwargs)
    return path
