"""Where the Hydra config tree ``conf/`` lives (no Hydra import: the simulator reads presets).

The tree ships inside the package (``crowdexp/conf``, package data), so a wheel composes and
reads presets without a checkout; the repository's top-level ``conf`` is a link to it.
"""

from __future__ import annotations

import os
from pathlib import Path

from crowdexp.errors import ConfigError

CONF_DIR = Path(__file__).resolve().parent / "conf"  # the package's conf/


def conf_dir() -> Path:
    """``$CROWDEXP_CONF`` if set, else the package's ``conf/`` (ConfigError if it is absent)."""
    path = Path(os.environ.get("CROWDEXP_CONF", CONF_DIR))
    if not (path / "config.yaml").exists():
        raise ConfigError(f"no Hydra config found at {path} (set CROWDEXP_CONF)")
    return path
