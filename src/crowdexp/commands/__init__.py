"""The command-line edge: each command's options (a dataclass of contracts) and entry point,
one module per command (``crowdexp <command>``; :mod:`crowdexp.cli` dispatches). The library
modules they call expose plain functions. ``crowdexp train`` (:mod:`crowdexp.commands.train`)
is a Hydra application."""
