"""Fast CPU kernels of the networks: the Deep Sets sum and the ``Linear, Tanh`` layers.

The Deep Sets sum is ``pooled[l] = sum_k mask[l, k] * psi(x[l, k])``; the neighbour MLP
``psi`` runs on ``L * K`` rows (20,480 per 2048-sample minibatch at K = 10). In eager PyTorch
each of its elementwise ops (bias, activation, mask, and their gradients) makes a pass over a
``[L * K, H]`` tensor that does not fit in cache. :class:`MaskedSetMLP` computes the same
function with a hand-written backward that

- packs the valid slots first: empty slots are never computed, and the mask multiply becomes a
  scatter-add into the owning sample;
- walks the rows in cache-sized chunks, so a matmul's output, its activation and its gradient are
  still in cache when the next op reads them.

Every other ``Linear, Tanh`` pair (proprioception, phi, the common MLP) runs through
:func:`run_mlp`: one matmul, then bias and tanh in one compiled pass (:mod:`crowdexp.rl.native`).

Both are ``autograd.Function`` s over the same ``nn.Linear`` parameters as the plain modules, so
the model, its checkpoints and its gradients (up to float round-off) are unchanged;
``tests/test_set_mlp.py`` checks outputs and gradients against the plain modules.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from crowdexp.rl import native

LEAKY_SLOPE = 0.01  # nn.LeakyReLU's default negative slope
CHUNK_ROWS = 2048  # rows per chunk: a [2048, 64] fp32 block is 512 KiB, inside L2


def _activate_(z: Tensor, activation: str) -> Tensor:
    """`activation` (relu | leaky_relu) applied in place to a pre-activation block ``[R, H]``."""
    if activation == "relu":
        return z.relu_()
    return nn.functional.leaky_relu_(z, LEAKY_SLOPE)


def _linear_activate(h: Tensor, w: Tensor, b: Tensor, out: Tensor, activation: str) -> Tensor:
    """``activation(h @ w.T + b)`` into ``out [R, H]`` (a contiguous block): for tanh the matmul
    then bias and tanh in one compiled pass over the block while it is in cache."""
    if activation == "tanh":
        return native.bias_tanh_(torch.mm(h, w.t(), out=out), b)
    return _activate_(torch.addmm(b, h, w.t(), out=out), activation)


def _activation_backward_(grad: Tensor, out: Tensor, grad_bias: Tensor, activation: str) -> Tensor:
    """Gradient through `activation` ``[R, H]``, from its *output* ``out``; adds its column sum
    (the layer's bias gradient) into ``grad_bias [H]``. `grad` may be overwritten."""
    if activation == "tanh":
        return native.tanh_backward(grad, out, grad_bias, out=grad)
    if activation == "relu":
        grad = torch.ops.aten.threshold_backward(grad, out, 0.0)
    else:
        grad = torch.ops.aten.leaky_relu_backward(grad, out, LEAKY_SLOPE, True)
    grad_bias += grad.sum(0)
    return grad


class MaskedSetMLP(torch.autograd.Function):
    """``pooled [L, H] = sum_k mask[l, k] * mlp(x[l, k])`` for ``x [L, K, F]``, ``mask [L, K]``.

    ``params`` are ``W_1, b_1, ..., W_n, b_n`` of the MLP's ``nn.Linear`` layers (weights
    ``[out, in]``), each layer followed by `activation` (tanh | relu | leaky_relu).
    """

    @staticmethod
    def forward(ctx, x: Tensor, mask: Tensor, activation: str, *params: Tensor) -> Tensor:
        L, K, F = x.shape
        weights, biases = params[0::2], params[1::2]
        slots = mask.reshape(L * K).nonzero().squeeze(1)  # [V] valid slots
        owner = torch.div(slots, K, rounding_mode="floor")  # [V] the sample of each slot
        rows = x.reshape(L * K, F).index_select(0, slots)  # [V, F] packed inputs
        V = rows.shape[0]
        outs = [x.new_empty((V, w.shape[0])) for w in weights]  # [V, H_i] activations
        pooled = x.new_zeros((L, weights[-1].shape[0]))  # [L, H]
        for s in range(0, V, CHUNK_ROWS):
            e = min(s + CHUNK_ROWS, V)
            h = rows[s:e]
            for w, b, out in zip(weights, biases, outs, strict=True):
                h = _linear_activate(h, w, b, out[s:e], activation)
            pooled.index_add_(0, owner[s:e], h)
        ctx.save_for_backward(rows, owner, *outs, *weights)
        ctx.activation, ctx.layers = activation, len(weights)
        return pooled

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_pooled: Tensor):
        rows, owner, *rest = ctx.saved_tensors
        n, activation = ctx.layers, ctx.activation
        outs, weights = rest[:n], rest[n:]
        # weight gradients accumulate as [in, out] (input.T @ grad): several times faster than
        # grad.T @ input when a layer's input is narrow (psi's first layer reads 4 features)
        grad_wt = [w.new_zeros((w.shape[1], w.shape[0])) for w in weights]
        # bias gradients are summed in float64 (the compiled tanh backward adds into them)
        grad_b = [w.new_zeros(w.shape[0], dtype=torch.float64) for w in weights]
        for s in range(0, rows.shape[0], CHUNK_ROWS):
            e = min(s + CHUNK_ROWS, rows.shape[0])
            g = grad_pooled.index_select(0, owner[s:e])  # [R, H]: d pooled / d psi(x) = 1
            for i in reversed(range(n)):
                g = _activation_backward_(g, outs[i][s:e], grad_b[i], activation)
                grad_wt[i].addmm_((outs[i - 1][s:e] if i > 0 else rows[s:e]).t(), g)
                if i > 0:
                    g = g @ weights[i]
        grads = [
            t for gw, gb in zip(grad_wt, grad_b, strict=True) for t in (gw.t().contiguous(), gb)
        ]
        return (None, None, None, *grads)


class LinearTanh(torch.autograd.Function):
    """``tanh(x @ W.T + b)`` for ``x [R, F]``, ``W [H, F]``: one matmul, then bias and tanh in one
    compiled pass; the backward takes the tanh gradient and the bias gradient in one pass and the
    weight gradient as ``x.T @ grad`` (the fast orientation for narrow inputs)."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        y = native.bias_tanh_(torch.mm(x, weight.t()), bias)
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        x, weight, y = ctx.saved_tensors
        grad_b = y.new_zeros(y.shape[1], dtype=torch.float64)
        g = native.tanh_backward(grad.contiguous(), y, grad_b)
        grad_w = torch.mm(x.t(), g).t().contiguous()
        grad_x = g @ weight if ctx.needs_input_grad[0] else None
        return grad_x, grad_w, grad_b.float()


def run_mlp(mlp: nn.Sequential, x: Tensor) -> Tensor:
    """``mlp(x)`` for ``x [*L, F]``, each ``Linear, Tanh`` pair through :class:`LinearTanh` where
    the Tanh module is set to the compiled kernel (its ``native`` flag) and `x` is CPU float32;
    any other module runs as itself."""
    layers, h, i = list(mlp), x, 0
    while i < len(layers):
        linear, act = layers[i], layers[i + 1] if i + 1 < len(layers) else None
        fused = isinstance(linear, nn.Linear) and getattr(act, "native", False)
        if not (fused and h.device.type == "cpu" and h.dtype == torch.float32):
            h, i = linear(h), i + 1  # any other module, or the plain path
            continue
        flat = h.reshape(-1, h.shape[-1])
        if torch.is_grad_enabled() and (flat.requires_grad or linear.weight.requires_grad):
            flat = LinearTanh.apply(flat, linear.weight, linear.bias)
        else:
            flat = native.bias_tanh_(torch.mm(flat, linear.weight.t()), linear.bias)
        h, i = flat.reshape(*h.shape[:-1], flat.shape[-1]), i + 2
    return h


def activation_name(mlp: nn.Sequential) -> str:
    """The activation of a ``Linear, activation, ...`` stack: tanh | relu | leaky_relu."""
    act = mlp[1]
    if isinstance(act, nn.Tanh):
        return "tanh"
    if isinstance(act, nn.ReLU):
        return "relu"
    if isinstance(act, nn.LeakyReLU) and act.negative_slope == LEAKY_SLOPE:
        return "leaky_relu"
    raise ValueError(f"no set kernel for activation {act!r}")


def masked_set_sum(x: Tensor, mask: Tensor, mlp: nn.Sequential) -> Tensor:
    """``sum_k mask * mlp(x)`` over slots: ``x [*L, K, F]``, ``mask [*L, K]`` -> ``[*L, H]``.

    `mlp` is a ``Linear, activation, Linear, activation, ...`` stack (see
    :func:`crowdexp.rl.networks.mlp`).
    """
    params = [p for m in mlp if isinstance(m, nn.Linear) for p in (m.weight, m.bias)]
    lead = x.shape[:-2]
    flat_x = x.reshape(-1, *x.shape[-2:])
    flat_mask = mask.reshape(flat_x.shape[:2])
    pooled = MaskedSetMLP.apply(flat_x, flat_mask, activation_name(mlp), *params)
    return pooled.reshape(*lead, pooled.shape[-1])
