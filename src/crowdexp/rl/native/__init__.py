"""Compiled helpers for the CPU hot path of training: float32 tanh, forward and backward.

The C source (``tanh.c`` beside this file) is compiled on first use with the system C compiler
(``$CC``, else ``cc``) into a per-user cache (``$CROWDEXP_CACHE``, else
``~/.cache/crowdexp``), keyed by a hash of the source and the flags, and loaded through
``ctypes``: no build step at install time, and nothing beyond a C compiler. Where there is no
compiler, the build fails, the CPU lacks AVX2 + FMA, or ``CROWDEXP_NATIVE=0`` is set, every
function here falls back to torch (one log line says so) and the results are torch's.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from torch import Tensor

log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("tanh.c")
CFLAGS = ["-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-strict-aliasing"]


def cache_dir() -> Path:
    """Where built libraries are kept: ``$CROWDEXP_CACHE`` or ``~/.cache/crowdexp``."""
    root = os.environ.get("CROWDEXP_CACHE") or Path.home() / ".cache" / "crowdexp"
    return Path(root) / "native"


def _build(compiler: str) -> Path:
    """Compile `SOURCE` into the cache (atomically, so concurrent jobs may race) and return it."""
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join([compiler, *CFLAGS, sys.platform]).encode())
    target = cache_dir() / f"tanh-{key.hexdigest()[:16]}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        built = Path(tmp) / target.name
        cmd = [compiler, *CFLAGS, str(SOURCE), "-o", str(built), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        os.replace(built, target)
    return target


@functools.cache
def library() -> ctypes.CDLL | None:
    """The loaded library, or None (with one log line saying why) where torch is used instead."""
    if os.environ.get("CROWDEXP_NATIVE", "1") == "0":
        log.info("native kernels off (CROWDEXP_NATIVE=0): torch's tanh is used")
        return None
    compiler = os.environ.get("CC") or "cc"
    if shutil.which(compiler) is None:
        log.warning("no C compiler (%s) found: torch's tanh is used (slower on the CPU)", compiler)
        return None
    try:
        lib = ctypes.CDLL(str(_build(compiler)))
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", b"") or b""
        log.warning("building the native tanh failed (%s %s): torch's tanh is used", err, detail)
        return None
    lib.crowdexp_tanh.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64]
    lib.crowdexp_tanh.restype = None
    lib.crowdexp_bias_tanh_.argtypes = [
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_int64,
        ctypes.c_int64,
    ]
    lib.crowdexp_bias_tanh_.restype = None
    lib.crowdexp_tanh_backward.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int64] * 2
    lib.crowdexp_tanh_backward.restype = None
    if not lib.crowdexp_tanh_vectorized():
        log.info("this CPU has no AVX2 + FMA: torch's tanh is used")
        return None
    return lib


def available() -> bool:
    """Whether the compiled kernels are in use in this process."""
    return library() is not None


def _native_ok(*tensors: Tensor) -> bool:
    return all(
        t.dtype == torch.float32 and t.device.type == "cpu" and t.is_contiguous() for t in tensors
    )


def bias_tanh_(y: Tensor, bias: Tensor) -> Tensor:
    """``y = tanh(y + bias)`` in place for ``y [R, H]``, ``bias [H]``: one pass (compiled)."""
    lib = library()
    if lib is None or y.dim() != 2 or not _native_ok(y, bias):
        return y.add_(bias).tanh_()
    lib.crowdexp_bias_tanh_(y.data_ptr(), bias.data_ptr(), y.shape[0], y.shape[1])
    return y


def tanh_backward(grad: Tensor, y: Tensor, grad_bias: Tensor, out: Tensor | None = None) -> Tensor:
    """Through ``y = tanh(z)`` for ``[R, H]`` blocks: returns ``grad * (1 - y^2)`` (written into
    `out`, which may be `grad`; a new tensor when None) and adds its column sums into
    ``grad_bias [H]`` (float64), in one compiled pass."""
    lib = library()
    ok = grad.dim() == 2 and _native_ok(grad, y) and grad_bias.is_contiguous()
    if lib is None or not ok or (out is not None and not _native_ok(out)):
        result = torch.ops.aten.tanh_backward(grad, y)
        grad_bias += result.sum(0)
        return result if out is None else out.copy_(result)
    out = torch.empty_like(grad) if out is None else out
    lib.crowdexp_tanh_backward(
        grad.data_ptr(), y.data_ptr(), out.data_ptr(), grad_bias.data_ptr(), *grad.shape
    )
    return out


def tanh(x: Tensor) -> Tensor:
    """``torch.tanh(x)`` (no autograd), through the compiled kernel for contiguous CPU float32
    tensors."""
    lib = library()
    if lib is None or not _native_ok(x):
        return torch.tanh(x)
    y = torch.empty_like(x)
    lib.crowdexp_tanh(x.data_ptr(), y.data_ptr(), x.numel())
    return y
