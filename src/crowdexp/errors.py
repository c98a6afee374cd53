"""One exception type for bad user input; the CLI prints it as a single line."""


def first_lines(e: BaseException | None, n: int = 2) -> str:
    """The first ``n`` non-empty lines of an exception's message, joined (a one-line error)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return " ".join(lines[:n]) if lines else type(e).__name__


class ConfigError(ValueError):
    """Bad user input (unknown name, out-of-range value, impossible scenario)."""


def check_choice(key: str, value: str, allowed) -> None:
    """Raise ConfigError naming `key` and the allowed values when `value` is not one of them."""
    allowed = sorted(allowed)
    if value not in allowed:
        raise ConfigError(f"{key}={value!r} is not known; allowed values: {', '.join(allowed)}")


class TrainingDiverged(RuntimeError):
    """Training produced a non-finite loss or parameter; the last good checkpoint is kept.

    Not bad input as such (the config passed its checks), so the CLI prints it as one line with
    exit code 1, the code of a failed run, rather than 2.
    """


class RunLocked(ConfigError):
    """Another live process is writing the run directory (exit code 2, like bad input)."""


class WriteFailed(RuntimeError):
    """A file could not be written (disk full, read-only, no permission, a directory in the
    way, ...): one line naming the path and what happened (:mod:`crowdexp.fileio`).

    Not bad input as such: the CLI prints it as one line with exit code 1, like a failed run.
    """


def threads_refused(what: str) -> str:
    """The one line that refuses runs side by side in threads of one process. They share
    torch's global random generator, which seeds each run's network initialisation
    (``torch.manual_seed(seed)`` then the layers), and the process's CPU clock, which each run
    reports as its cost; so a seeded run's numbers would depend on how the threads interleave
    (measured: a two-seed grid gave other metrics and weights with backend=threading, n_jobs=2
    than with loky at n_jobs=1 or 2, which agree bit for bit)."""
    return (
        f"{what}: runs in threads of one process share torch's random generator and CPU clock, "
        "so seeded runs would not repeat; allowed: processes (backend=loky, the default, or "
        "dask workers with one thread each) or n_jobs=1"
    )
