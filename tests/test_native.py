"""The compiled CPU kernels (crowdexp.rl.native) against torch, and their fallback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from crowdexp.rl import native

needs_native = pytest.mark.skipif(
    not native.available(), reason="no C compiler or no AVX2 + FMA: the torch fallback is used"
)
EPS = torch.finfo(torch.float32).eps


@needs_native
def test_tanh_is_within_a_few_ulp_of_the_exact_value():
    # every 4e-6 over [-10, 10]: the polynomial's range, the clamp and the saturated tails
    x = torch.linspace(-10, 10, 5_000_001)
    exact = torch.tanh(x.double())
    got = native.tanh(x).double()
    assert (got - exact).abs().max() <= 6 * EPS  # absolute: tanh is at most 1
    relative = ((got - exact).abs() / exact.abs()).nan_to_num(0.0)
    assert relative.max() <= 3 * EPS
    assert (got.abs() <= 1).all()
    assert torch.equal(got.sign(), exact.sign())  # odd and sign-preserving


@needs_native
def test_tanh_special_values():
    x = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e-30, -3e-4, 3e38])
    y = native.tanh(x)
    assert torch.isnan(y[0])
    assert y[1:3].tolist() == [1.0, -1.0]
    assert torch.equal(torch.signbit(y[3:5]), torch.tensor([False, True]))  # -0 stays -0
    assert y[5:7].tolist() == x[5:7].tolist()  # tanh(x) = x in float below 4e-4
    assert y[7] == 1.0


@needs_native
def test_tanh_of_every_length():
    # the 8-wide loop and the scalar tail give the same bits for the same value
    x = torch.randn(1000) * 3
    whole = native.tanh(x)
    for n in (1, 7, 8, 9, 15, 16, 17):
        assert torch.equal(native.tanh(x[:n].clone()), whole[:n])


@needs_native
def test_bias_tanh_matches_torch():
    torch.manual_seed(0)
    for rows, cols in [(2048, 64), (33, 13), (5, 128), (1, 3)]:
        y, b = torch.randn(rows, cols) * 2, torch.randn(cols)
        want = torch.tanh(y + b)
        torch.testing.assert_close(native.bias_tanh_(y, b), want, rtol=0, atol=4e-7)
        torch.testing.assert_close(y, want, rtol=0, atol=4e-7)  # in place


@needs_native
def test_tanh_backward_matches_torch():
    torch.manual_seed(1)
    for rows, cols in [(2048, 64), (100, 136), (33, 13), (1, 9)]:
        grad, y = torch.randn(rows, cols), torch.rand(rows, cols) * 2 - 1
        bias_grad = torch.full((cols,), 0.5, dtype=torch.float64)
        want = torch.ops.aten.tanh_backward(grad, y)
        out = native.tanh_backward(grad, y, bias_grad)
        torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-7)
        in_place = grad.clone()
        assert native.tanh_backward(in_place, y, bias_grad.clone(), out=in_place) is in_place
        assert torch.equal(in_place, out)
        torch.testing.assert_close(bias_grad, want.double().sum(0) + 0.5, rtol=1e-6, atol=1e-5)


def test_fallbacks_on_other_dtypes_and_layouts():
    x = torch.randn(6, 5, dtype=torch.float64)
    assert torch.equal(native.tanh(x), torch.tanh(x))  # not float32: torch's
    t = torch.randn(5, 6).t()  # not contiguous
    torch.testing.assert_close(native.tanh(t), torch.tanh(t), rtol=0, atol=4e-7)
    y = torch.randn(4, 3, dtype=torch.float64)
    b = torch.randn(3, dtype=torch.float64)
    torch.testing.assert_close(native.bias_tanh_(y.clone(), b), torch.tanh(y + b))


def test_switched_off_by_environment_gives_torch_results():
    code = (
        "import torch; from crowdexp.rl import native\n"
        "x = torch.randn(1000) * 3\n"
        "assert not native.available()\n"
        "assert torch.equal(native.tanh(x), torch.tanh(x))\n"
        "print('ok')\n"
    )
    env = {**os.environ, "CROWDEXP_NATIVE": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_no_compiler_falls_back_with_one_warning(tmp_path):
    code = (
        "import logging, torch; logging.basicConfig(level=logging.WARNING)\n"
        "from crowdexp.rl import native\n"
        "x = torch.randn(100)\n"
        "assert torch.equal(native.tanh(x), torch.tanh(x)) and not native.available()\n"
    )
    env = {**os.environ, "CC": "no-such-compiler", "CROWDEXP_CACHE": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stderr.count("no C compiler (no-such-compiler)") == 1


@needs_native
def test_build_goes_to_the_cache_once(tmp_path):
    code = "from crowdexp.rl import native; assert native.available()"
    env = {**os.environ, "CROWDEXP_CACHE": str(tmp_path)}
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
    built = list((tmp_path / "native").glob("tanh-*.so"))
    assert len(built) == 1


def test_fused_linear_tanh_values_and_gradients():
    from crowdexp.rl.networks import Tanh, mlp
    from crowdexp.rl.set_mlp import run_mlp

    torch.manual_seed(0)
    layers = mlp(8, [32, 16], "tanh")
    x = torch.randn(5, 64, 8).requires_grad_()  # any leading dims
    params = [x, *layers.parameters()]
    fused = run_mlp(layers, x)
    plain = layers(x)  # the modules themselves: torch's tanh
    torch.testing.assert_close(fused, plain, rtol=0, atol=1e-6)
    upstream = torch.randn_like(plain)
    for a, b in zip(
        torch.autograd.grad(fused, params, upstream),
        torch.autograd.grad(plain, params, upstream),
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(run_mlp(layers, x), plain, rtol=0, atol=1e-6)
    for module in layers:
        if isinstance(module, Tanh):
            module.native = False  # the plain path: the modules, bit for bit
    assert torch.equal(run_mlp(layers, x), plain)
