"""Strict JSON out of the tool: non-finite floats become ``null`` (never ``NaN`` or ``Infinity``).

Python's ``json`` writes ``NaN`` by default, which is not JSON and which strict parsers (``jq``,
JavaScript, ``json.loads(..., parse_constant=...)``) reject. Every command that prints or writes
JSON goes through :func:`dumps`.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def strict(obj: Any) -> Any:
    """A copy of ``obj`` with every NaN/inf float (Python or numpy) replaced by None.

    Dicts, lists and tuples are walked; numpy scalars and 0-d arrays become Python numbers,
    other numpy arrays become lists. Anything else is returned unchanged.
    """
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def dumps(obj: Any, **kwargs) -> str:
    """``json.dumps`` of :func:`strict` (obj) with ``allow_nan=False``; other options as json's."""
    return json.dumps(strict(obj), allow_nan=False, **kwargs)
