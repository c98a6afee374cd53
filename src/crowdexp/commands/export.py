"""``crowdexp export``: a trained run as a shipped policy (:mod:`crowdexp.runs.policies`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crowdexp.params import check_name, param


@dataclass
class ExportOptions:
    """Options of ``crowdexp export``."""

    run_dir: str = param("", "trained run directory (config.yaml, checkpoint.pt)")
    name: str = param("", "the policy's name: the directory OUT/NAME",
                      check=lambda key, v: v == "" or check_name(key, v))  # fmt: skip
    out: str = param("outputs/policies", "shipped policies go here (results/policies: the "
                     "committed ones, which names resolve to)")  # fmt: skip
    episodes: int = param(
        4, "evaluation episodes per action mode recorded in meta.json", ge=1, le=10_000
    )
    overwrite: bool = param(False, "replace an existing shipped policy of that name")

    def validate(self) -> None:
        from crowdexp.errors import ConfigError
        from crowdexp.paths import check_writable_dir

        if not self.run_dir or not self.name:
            raise ConfigError(
                "export: allowed: crowdexp export RUN_DIR name=NAME [out=outputs/policies] "
                "[episodes=4] [overwrite=false]"
            )
        check_writable_dir("out", self.out)


def export_main(args: list[str]) -> dict:
    """``crowdexp export RUN_DIR name=NAME [out=outputs/policies] [episodes=4]
    [overwrite=false]``: write OUT/NAME (weights.pt, config.yaml, meta.json); prints its meta."""
    from crowdexp.command_options import parse_command
    from crowdexp.runs.policies import export_run

    opts = parse_command(ExportOptions, args, "export", ("run_dir",))
    return export_run(Path(opts.run_dir), opts.name, Path(opts.out), opts.episodes, opts.overwrite)
