"""The CPU set kernel (crowdexp.rl.set_mlp) against the plain modules it replaces."""

from __future__ import annotations

from unittest import mock

import pytest
import torch

from crowdexp.config import RunConfig, build_env
from crowdexp.registry import option
from crowdexp.rl import networks
from crowdexp.rl.networks import ActorCritic, ModelConfig, mlp
from crowdexp.rl.ppo import collect_rollout, ppo_losses
from crowdexp.rl.set_mlp import CHUNK_ROWS, masked_set_sum


def plain_masked_sum(x, mask, psi):
    return (psi(x) * mask.unsqueeze(-1).to(x.dtype)).sum(-2)


@pytest.mark.parametrize("activation", ["tanh", "relu", "leaky_relu"])
@pytest.mark.parametrize("lead", [(7,), (3, 5), (CHUNK_ROWS // 4,)])
def test_kernel_matches_plain_values_and_gradients(activation, lead):
    # lead (512,) x K = 10 slots -> ~4,600 valid rows: three chunks, the last one partial
    torch.manual_seed(0)
    K, F = 10, 4
    psi = mlp(F, [16, 8], activation)
    x = torch.randn(*lead, K, F, requires_grad=True)
    mask = torch.rand(*lead, K) < 0.9
    mask.view(-1, K)[0] = False  # one sample sees nobody: its sum is exactly 0
    upstream = torch.randn(*lead, 8)
    params = list(psi.parameters())

    fast = masked_set_sum(x, mask, psi)
    plain = plain_masked_sum(x, mask, psi)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    assert (fast.view(-1, 8)[0] == 0).all()
    g_fast = torch.autograd.grad(fast, params, upstream)
    g_plain = torch.autograd.grad(plain, params, upstream)
    for a, b in zip(g_fast, g_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_kernel_with_no_valid_slot_at_all():
    psi = mlp(4, [8], "tanh")
    x = torch.randn(5, 3, 4)
    mask = torch.zeros(5, 3, dtype=torch.bool)
    out = masked_set_sum(x, mask, psi)
    assert out.shape == (5, 8) and (out == 0).all()
    grads = torch.autograd.grad(out.sum(), list(psi.parameters()))
    assert all((g == 0).all() for g in grads)


def test_kernel_is_permutation_invariant():
    torch.manual_seed(1)
    psi = mlp(4, [16, 16], "tanh")
    x = torch.randn(6, 10, 4)
    mask = torch.rand(6, 10) < 0.7
    perm = torch.randperm(10)
    torch.testing.assert_close(
        masked_set_sum(x, mask, psi), masked_set_sum(x[:, perm], mask[:, perm], psi)
    )


@pytest.mark.parametrize("perception", ["agents", "rays", "hybrid"])
@pytest.mark.parametrize("pooling", ["sum", "mean"])
def test_fast_path_same_losses_and_gradients_as_plain(perception, pooling):
    # a real minibatch: one circle12 rollout of the untrained reference network
    cfg = RunConfig(perception=option("perception", perception).default())
    cfg.ppo.num_envs = 1
    cfg.max_steps = 40
    env = build_env(cfg)
    torch.manual_seed(0)
    model = ActorCritic(env.observation_shapes, 2, ModelConfig(pooling=pooling))
    rollout, _ = collect_rollout(env, model, seed=0)
    live = rollout.live.reshape(-1)
    obs = {k: v.reshape(-1, *v.shape[2:])[live] for k, v in rollout.obs.items()}
    actions = rollout.actions.reshape(-1, 2)[live]
    old_logprob = rollout.logprobs.reshape(-1)[live]
    old_value = rollout.values.reshape(-1)[live]
    adv = torch.randn(old_value.shape, generator=torch.Generator().manual_seed(1))

    def losses_and_grads(fast: bool):
        model.fast_kernel = fast
        logprob, entropy, value = model.evaluate(obs, actions)
        pg, v_loss, _, _ = ppo_losses(logprob, old_logprob, adv, value, old_value, adv, 0.2)
        loss = pg + 0.5 * v_loss - 0.01 * entropy.mean()
        grads = torch.autograd.grad(loss, list(model.parameters()))
        return torch.stack([pg, v_loss]), grads

    with mock.patch.object(networks, "masked_set_sum", wraps=networks.masked_set_sum) as kernel:
        loss_fast, g_fast = losses_and_grads(True)
    assert kernel.call_count == (0 if perception == "rays" else 2)  # actor and critic trunks
    loss_plain, g_plain = losses_and_grads(False)
    torch.testing.assert_close(loss_fast, loss_plain, rtol=1e-5, atol=1e-6)
    for a, b in zip(g_fast, g_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    # the rollout's values, computed after the loop in one batch, are V(o_t) of each step
    model.fast_kernel = True
    with torch.no_grad():
        step_value = model.value({k: v[5] for k, v in rollout.obs.items()})
    torch.testing.assert_close(rollout.values[5], step_value, rtol=1e-5, atol=1e-5)
