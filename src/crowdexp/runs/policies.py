"""Shipped policies: a trained run's network as a small weights-only directory.

``results/policies/<name>/`` (written by ``crowdexp export RUN_DIR name=<name>``) holds:

- ``weights.pt``: the policy network's ``state_dict``, float32 as trained: the actor (its
  trunk, head and ``log_std``, :data:`ACTOR_KEYS`) as plain tensors, without the critic and
  the optimizer state (training needs them, acting does not), ``torch.save``-d and read back
  with ``torch.load(..., weights_only=True)``, so loading it never runs pickled code;
- ``config.yaml``: the run's config (perception, frame, dynamics, reward, model sizes,
  scenario, ...), complete, as a run directory's, read by
  :func:`crowdexp.runs.rundir.load_run_config`;
- ``meta.json``: :data:`FORMAT`, the source run (directory, label, fingerprint, seed), the
  iterations trained, the weights' size and SHA-256, and the evaluation made at export from
  the shipped files themselves (``crowdexp evaluate NAME episodes=<its episodes>`` repeats it).

Wherever a command takes a run directory (``evaluate``, ``render``, ``validate``), it takes a
shipped policy by path or by name (:func:`resolve`): a name is looked up under
``$CROWDEXP_POLICIES`` if set, else under the ``results/policies/`` of the checkout this
package runs from (a source checkout or an editable install; a wheel carries no ``results/``:
point ``CROWDEXP_POLICIES`` at a copy, or give the path). Damaged or foreign files give one
:class:`~crowdexp.errors.ConfigError` line naming the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import replace
from pathlib import Path

import torch

from crowdexp.errors import ConfigError
from crowdexp.fileio import atomic_directory, save_torch, write_text, write_yaml
from crowdexp.runs.rundir import first_line

FORMAT = "crowdexp-policy/1"
WEIGHTS, CONFIG, META = "weights.pt", "config.yaml", "meta.json"
FILES = (WEIGHTS, CONFIG, META)
ACTOR_KEYS = ("actor_", "log_std")  # the state_dict entries of the policy (the critic's: critic_)
PROJECT_POLICIES = Path(__file__).resolve().parents[3] / "results" / "policies"


def policies_dir() -> Path:
    """Where names resolve: ``$CROWDEXP_POLICIES``, else the checkout's ``results/policies``."""
    return Path(os.environ.get("CROWDEXP_POLICIES") or PROJECT_POLICIES)


def shipped_names() -> list[str]:
    """The shipped policies under :func:`policies_dir` (directories with a ``meta.json``)."""
    root = policies_dir()
    return sorted(p.name for p in root.iterdir() if (p / META).is_file()) if root.is_dir() else []


def resolve(spec: str | Path) -> Path:
    """The directory ``spec`` stands for: itself if it is a directory, else a shipped policy's
    under :func:`policies_dir` when ``spec`` is a bare name of one, else ``Path(spec)`` as given
    (the caller names what is missing)."""
    path = Path(spec)
    if path.is_dir() or len(path.parts) != 1:
        return path
    named = policies_dir() / str(spec)
    return named if named.is_dir() else path


def shipped_help() -> str:
    """What a shipped policy is and which names there are, for error messages."""
    names = ", ".join(shipped_names()) or "none"
    return f"config.yaml, weights.pt, meta.json; shipped names under {policies_dir()}: {names}"


def is_shipped(path: str | Path) -> bool:
    """Whether ``path`` is a shipped policy's directory (it has a ``meta.json`` or a
    ``weights.pt``, a run's has neither)."""
    return (Path(path) / META).is_file() or (Path(path) / WEIGHTS).is_file()


def _finite(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x)


def read_meta(policy_dir: Path) -> dict:
    """``meta.json`` of a shipped policy, checked: a JSON object of :data:`FORMAT` with its
    weights' ``sha256`` and ``bytes``; ConfigError naming the file otherwise."""
    path = Path(policy_dir) / META
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ConfigError(f"{path} cannot be read ({first_line(e)[:120]}): damaged?") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ConfigError(
            f"{path} is not a crowdexp shipped policy (format {got!r}, not {FORMAT!r})"
        )
    weights = meta.get("weights")
    if (not isinstance(weights, dict) or not isinstance(weights.get("sha256"), str)
            or not isinstance(weights.get("bytes"), int)):  # fmt: skip
        raise ConfigError(f"{path} is damaged: weights.sha256 / weights.bytes are missing")
    return meta


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_weights(policy_dir: Path, device="cpu") -> dict[str, torch.Tensor]:
    """The ``state_dict`` in ``weights.pt``, read with ``weights_only=True`` (a pickle that
    would run code is refused) and checked against ``meta.json`` (size, SHA-256) and for plain,
    finite tensors; ConfigError naming the file otherwise."""
    policy_dir = Path(policy_dir)
    meta = read_meta(policy_dir)
    path = policy_dir / WEIGHTS
    if not path.is_file():
        raise ConfigError(f"{path} is missing (a shipped policy holds {', '.join(FILES)})")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickled code, truncated, not a torch file
        code = re.search(r"(?i)unsupported (?:global: )?GLOBAL ([\w.]+)", str(e))
        if code:
            why = f"it holds pickled code, {code.group(1)}"
        elif "Weights only load failed" in str(e):
            why = "it holds pickled objects other than tensors"
        else:
            why = f"{type(e).__name__}: {first_line(e)}"
        raise ConfigError(
            f"{path} is not a weights-only file of plain tensors (torch.load(weights_only=True) "
            f"refused it: {why[:120]}); nothing in it was run"
        ) from None
    if not isinstance(state, dict) or not state:
        raise ConfigError(f"{path} is not a state dict of tensors ({type(state).__name__})")
    bad = [k for k, v in state.items() if not isinstance(k, str) or not torch.is_tensor(v)]
    if bad:
        raise ConfigError(f"{path} is damaged: entry {bad[0]!r} is not a named tensor")
    nonfinite = [k for k, v in state.items() if v.is_floating_point() and not
                 bool(torch.isfinite(v).all())]  # fmt: skip
    if nonfinite:
        raise ConfigError(f"{path} is damaged: entry {nonfinite[0]!r} is not finite")
    want = meta["weights"]
    if path.stat().st_size != want["bytes"] or _sha256(path) != want["sha256"]:
        raise ConfigError(
            f"{path} is not the file {policy_dir / META} describes (size or SHA-256 differ): "
            "damaged or replaced; export the policy again"
        )
    return state


def load_actor(model, state: dict, path: Path) -> None:
    """The shipped actor into ``model`` (an ``ActorCritic``: its critic stays as built, unused
    by actions); ConfigError when the weights do not fit the policy's ``config.yaml``."""
    why = None
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        why = first_line(e)[:120]
    else:
        lacking = [k for k in missing if k.startswith(ACTOR_KEYS)]
        if unexpected or lacking:
            why = f"unexpected {unexpected[0]!r}" if unexpected else f"no {lacking[0]!r}"
    if why:
        raise ConfigError(
            f"{path} does not match {Path(path).parent / CONFIG} (perception or model differ: "
            f"{why})"
        )


def check_shipped(policy_dir: Path) -> None:
    """Every file of a shipped policy readable and consistent (ConfigError naming one)."""
    from crowdexp.runs.rundir import load_run_config

    load_weights(policy_dir)
    load_run_config(Path(policy_dir))


def record_policy(policy_dir: Path, path: Path) -> Path:
    """One mean-action evaluation episode of a shipped policy in its own scenario, saved as
    ``path`` (a trajectory ``.npz`` as a run's, :func:`crowdexp.runs.train.record_trajectory`)."""
    from crowdexp.config import build_env
    from crowdexp.runs.rundir import load_run_config, save_npz
    from crowdexp.runs.train import load_model, model_policy, record_trajectory

    cfg = load_run_config(Path(policy_dir))
    env = build_env(cfg)
    model = load_model(Path(policy_dir), cfg, env)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_npz(Path(path), record_trajectory(env, model_policy(model, "mean")))
    return Path(path)


# ------------------------------------------------------------------------------------ export
def _portable(path: Path) -> str:
    """``path`` as meta.json records it: relative to the working directory when below it, else
    only its name (an absolute path would name the machine it was exported on)."""
    if not path.is_absolute():
        return str(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path.name


def export_run(run_dir: Path, name: str, out: Path, episodes: int = 4,
               overwrite: bool = False) -> dict:  # fmt: skip
    """Write the trained run in ``run_dir`` as the shipped policy ``out/name`` (module
    docstring) and return its meta. The evaluation recorded in ``meta.json`` is made from the
    written files, as ``crowdexp evaluate`` reads them (``episodes`` per action mode, the
    run's own scenario, seeds ``EVAL_SEED + k``). An existing ``out/name`` is replaced only with
    ``overwrite`` and only if it is a shipped policy; files go through a temporary directory,
    so a kill never leaves half a policy."""
    from omegaconf import OmegaConf

    from crowdexp import __version__
    from crowdexp.config import build_env
    from crowdexp.jsonio import dumps
    from crowdexp.runs.rundir import load_checkpoint, load_run_config, read_summary, run_identity
    from crowdexp.runs.train import EVAL_SEED, evaluate_model, load_model

    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if is_shipped(run_dir):
        raise ConfigError(
            f"export: {run_dir} is a shipped policy already; allowed: a run directory"
        )
    if not (run_dir / "config.yaml").is_file() or not ckpt_path.is_file():
        raise ConfigError(f"export: {run_dir} is not a run directory (needs config.yaml, "
                          "checkpoint.pt)")  # fmt: skip
    cfg = load_run_config(run_dir)
    ckpt = load_checkpoint(ckpt_path, "cpu")
    target = Path(out) / name
    if target.is_file() or (target.is_dir() and any(target.iterdir())):
        if not overwrite:
            raise ConfigError(f"export: {target} exists; allowed: another name, or overwrite=true")
        if not is_shipped(target):
            raise ConfigError(
                f"export: {target} exists and is not a shipped policy; nothing was written "
                "(overwrite=true replaces only a shipped policy)"
            )
    with atomic_directory(target) as tmp:
        # plain tensors, each with its own storage (a view would save its whole base)
        state = {k: v.detach().cpu().clone().contiguous() for k, v in ckpt["model"].items()
                 if k.startswith(ACTOR_KEYS)}  # fmt: skip
        save_torch(tmp / WEIGHTS, state, fsync=False)
        shipped_cfg = replace(cfg, run_dir=None, resume=False, overwrite=False)
        write_yaml(tmp / CONFIG, OmegaConf.structured(shipped_cfg))
        identity = ckpt.get("identity") or run_identity(cfg)
        summary_path = run_dir / "summary.json"
        summary = read_summary(summary_path) if summary_path.is_file() else None
        meta = {
            "format": FORMAT,
            "name": name,
            "source": {
                "run_dir": _portable(run_dir),
                "label": cfg.label(),
                "fingerprint": identity.get("fingerprint"),
                "seed": cfg.seed,
            },
            "iterations": int(ckpt["iteration"]),
            "train_time_s": ckpt["elapsed"],
            "train_cpu_s": ckpt.get("cpu_elapsed"),
            "weights": {
                "file": WEIGHTS,
                "bytes": (tmp / WEIGHTS).stat().st_size,
                "sha256": _sha256(tmp / WEIGHTS),
                "tensors": len(state),
                "parameters": sum(v.numel() for v in state.values()),
            },
            "versions": {"crowdexp": __version__, "torch": torch.__version__},
        }
        write_text(tmp / META, dumps(meta, indent=2))  # readable before the evaluation
        cfg_read = load_run_config(tmp)  # evaluated as a user's command will read it
        env = build_env(cfg_read)
        evaluation = evaluate_model(env, load_model(tmp, cfg_read, env), episodes)
        meta["evaluation"] = {"episodes": episodes, "first_seed": EVAL_SEED,
                              "scenario": cfg_read.scenario.label(), **evaluation}  # fmt: skip
        if summary is not None:
            own = {k: summary[k] for k in ("sampled", "mean_action")}
            meta["run_summary"] = {"episodes": cfg.eval_episodes, **own}
        write_text(tmp / META, dumps(meta, indent=2) + "\n")
    return {"policy": str(target), **meta}
