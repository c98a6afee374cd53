"""Where the Hydra config tree ``conf/`` lives (no Hydra import: the simulator reads presets)."""

from __future__ import annotations

import os
from pathlib import Path

from crowdexp.errors import ConfigError

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"  # the repository's conf/


def conf_dir() -> Path:
    """``$CROWDEXP_CONF`` if set, else the repository's ``conf/`` (ConfigError if it is absent)."""
    path = Path(os.environ.get("CROWDEXP_CONF", CONF_DIR))
    if not (path / "config.yaml").exists():
        raise ConfigError(f"no Hydra config found at {path} (set CROWDEXP_CONF)")
    return path
