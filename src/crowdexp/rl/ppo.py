"""Shared-parameter PPO with GAE for batched crowds (SPEC section 8), one file, algorithm order.

Every agent of every environment is an independent learner sharing one `ActorCritic`; each
iteration resets the ``B`` environments, collects one full ``T``-step episode of all ``N`` agents
(``M = B * N`` trajectories), and trains on the live transitions only.

Shapes: ``T`` steps, ``M`` agents (flattened ``[B, N]``), ``S`` live samples, ``A = 2`` action dims.

Episode bookkeeping uses masks, not branches:
- ``live[t]``: the agent was not done before step ``t``; only live transitions are samples;
- ``terminated[t]``: the agent reached its goal at step ``t`` (no bootstrap after it);
- an agent still live after step ``T`` is truncated by the time limit: bootstrap with
  ``last_value = V(obs_T)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from crowdexp.params import COUNT_MAX, SCALE_MAX, param
from crowdexp.rl.networks import ActorCritic


@dataclass
class PPOConfig:
    """PPO hyperparameters; defaults are the reference egocentric + polar_vel values."""

    lr: float = param(8.75e-5, "Adam learning rate", gt=0, le=1)
    gamma: float = param(0.99259, "discount factor", gt=0, le=1)
    gae_lambda: float = param(0.89111, "GAE lambda", ge=0, le=1)
    clip_coef: float = param(0.14338, "surrogate clipping coefficient epsilon", gt=0, le=10)
    target_kl: float = param(0.01837, "stop the update after a minibatch whose approx KL exceeds "
                             "this (.inf disables)", gt=0, inf_ok=True)  # fmt: skip
    ent_coef: float = param(0.01767, "initial entropy bonus coefficient", ge=0, le=SCALE_MAX)
    ent_decay: float = param(0.1, "factor applied to the entropy coefficient every "
                             "`ent_decay_every` iterations", gt=0, le=1)  # fmt: skip
    ent_decay_every: int = param(500, "iterations between two entropy decays", ge=1, le=COUNT_MAX)
    vf_coef: float = param(0.5, "value loss coefficient", ge=0, le=SCALE_MAX)
    max_grad_norm: float = param(0.5, "global gradient-norm clip (inf: none)", gt=0, inf_ok=True)
    epochs: int = param(20, "passes over the live samples per iteration", ge=1, le=10_000)
    minibatch_size: int = param(2048, "samples per minibatch (the last one of an epoch may be "
                                "smaller)", ge=1, le=100_000_000)  # fmt: skip
    iterations: int = param(1000, "training iterations (one episode per environment each)",
                            ge=1, le=COUNT_MAX)  # fmt: skip
    num_envs: int | None = param(None, "environments per iteration (null: the scenario's "
                                 "reference count, SPEC 8)", ge=1, le=65_536)  # fmt: skip
    norm_adv: bool = param(True, "normalise advantages per minibatch")
    clip_vloss: bool = param(False, "clip the value loss around the old values like the "
                             "surrogate")  # fmt: skip
    anneal_lr: bool = param(False, "decay the learning rate linearly from `lr` towards 0 over "
                            "the iterations (CleanRL)")  # fmt: skip


def make_optimizer(model: nn.Module, lr: float) -> torch.optim.Adam:
    """Adam (eps 1e-5, CleanRL), the fused single-kernel implementation where torch has one."""
    device = next(model.parameters()).device.type
    return torch.optim.Adam(model.parameters(), lr=lr, eps=1e-5, fused=device in ("cpu", "cuda"))


def learning_rate(cfg: PPOConfig, iteration: int) -> float:
    """Learning rate of `iteration` (0-based): ``lr``, or ``lr * (1 - it / iterations)``."""
    return cfg.lr * (1.0 - iteration / cfg.iterations) if cfg.anneal_lr else cfg.lr


def entropy_coef(cfg: PPOConfig, iteration: int) -> float:
    """Entropy coefficient at `iteration` (0-based): ``ent_coef * ent_decay ** (it // every)``."""
    return cfg.ent_coef * cfg.ent_decay ** (iteration // cfg.ent_decay_every)


@dataclass
class Rollout:
    """One episode of every agent, time first."""

    obs: dict[str, Tensor]  # each [T, M, *shape]
    actions: Tensor  # [T, M, A]
    logprobs: Tensor  # [T, M] log pi_old(a | o), summed over action dims
    values: Tensor  # [T, M] V_old(o)
    rewards: Tensor  # [T, M]
    terminated: Tensor  # [T, M] bool, goal reached at this step
    live: Tensor  # [T, M] bool, not done before this step
    last_value: Tensor  # [M] V_old(obs_T), bootstrap for agents truncated at T

    def episode_return(self) -> Tensor:
        """Undiscounted return of each agent over its live steps ``[M]``."""
        return (self.rewards * self.live).sum(0)


# rollout
def collect_rollout(env, model: ActorCritic, seed: int | None = None) -> tuple[Rollout, list]:
    """Reset `env` with `seed` and run exactly ``env.max_steps`` steps, sampling every agent.

    The action noise is drawn from a generator seeded with `seed` (global RNG when None), so a
    seeded rollout is reproducible. Returns the rollout and the list of the ``T`` step infos.
    The loop has no host syncs: everything is written into preallocated ``[T, M, ...]`` buffers.
    Only the actor runs inside the loop; the critic values ``V_old(o_t)`` are computed after it
    in one batched call (the weights do not change during the rollout).
    """
    device = env.device
    gen = None if seed is None else torch.Generator(device=device).manual_seed(seed)
    obs = env.reset(seed=seed)
    B, N, T = env.num_envs, env.num_agents, env.max_steps  # N after the reset (the ring draws it)
    M = B * N
    # the buffers are ordinary tensors, made before inference mode: the update trains on them
    obs_buf = {k: v.new_empty((T, M, *v.shape[2:])) for k, v in obs.items()}
    act_dim = model.log_std.numel()
    actions = torch.empty((T, M, act_dim), device=device)
    logprobs = torch.empty((T, M), device=device)
    values = torch.empty((T, M), device=device)
    last_value = torch.empty(M, device=device)
    rewards = torch.empty((T, M), device=device)
    terminated = torch.empty((T, M), dtype=torch.bool, device=device)
    live = torch.empty((T, M), dtype=torch.bool, device=device)
    done_before = torch.zeros(M, dtype=torch.bool, device=device)
    infos = []
    # inference mode: no autograd bookkeeping at all, ~1.2-1.3x cheaper per step than no_grad
    # for these tiny ops; the tensors it makes (the env's state, the infos) are read-only
    # outside it. The plain path (`model.fast_kernel = False`, the reference the fast path is
    # measured against) keeps no_grad.
    with torch.inference_mode() if model.fast_kernel else torch.no_grad():
        for t in range(T):
            flat = {}
            for k, v in obs.items():
                obs_buf[k][t] = v.reshape(M, *v.shape[2:])
                flat[k] = obs_buf[k][t]
            action, logprob = model.sample(flat, gen)
            obs, reward, done, info = env.step(action.view(B, N, act_dim))
            done = done.reshape(M)
            actions[t], logprobs[t] = action, logprob
            rewards[t] = reward.reshape(M)
            live[t] = ~done_before
            terminated[t] = done & ~done_before
            done_before = done_before | done
            infos.append(info)
        # values of every visited observation, and the bootstrap value of the last one
        values.view(-1).copy_(
            model.value({k: v.reshape(T * M, *v.shape[2:]) for k, v in obs_buf.items()})
        )
        last_value.copy_(model.value({k: v.reshape(M, *v.shape[2:]) for k, v in obs.items()}))
    rollout = Rollout(obs_buf, actions, logprobs, values, rewards, terminated, live, last_value)
    return rollout, infos


# generalised advantage estimation
def compute_gae(
    rewards: Tensor,
    values: Tensor,
    terminated: Tensor,
    live: Tensor,
    last_value: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """GAE over per-agent trajectories; all inputs ``[T, M]`` except ``last_value [M]``.

    ``delta_t = r_t + gamma * V_{t+1} * (1 - term_t) - V_t`` with ``V_T = last_value``;
    ``A_t = live_t * (delta_t + gamma * lam * (1 - term_t) * A_{t+1})``. Non-live steps have
    advantage and return 0 and never leak into live ones (a live agent that is not terminated at
    ``t`` is live at ``t + 1``, so the recursion only links live steps).
    Returns ``(advantages [T, M], returns [T, M])``, ``returns = A + V`` on live steps.
    """
    T = rewards.shape[0]
    live_f = live.to(rewards.dtype)
    not_term = 1.0 - terminated.to(rewards.dtype)
    advantages = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_value * not_term[t] - values[t]
        next_adv = live_f[t] * (delta + gamma * lam * not_term[t] * next_adv)
        advantages[t] = next_adv
        next_value = values[t]
    returns = (advantages + values) * live_f
    return advantages, returns


# losses
def ppo_losses(
    new_logprob: Tensor,
    old_logprob: Tensor,
    advantages: Tensor,
    new_value: Tensor,
    old_value: Tensor,
    returns: Tensor,
    clip_coef: float,
    clip_vloss: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Clipped surrogate and value loss on one minibatch (all inputs ``[S]``).

    Returns ``(policy_loss, value_loss, approx_kl, clipfrac)``; the last two are detached
    diagnostics, ``approx_kl = mean((ratio - 1) - log ratio)``.
    """
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()

    # policy loss
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2).mean()

    # value loss
    if clip_vloss:
        v_clipped = old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef)
        v_loss_max = torch.max((new_value - returns) ** 2, (v_clipped - returns) ** 2)
        v_loss = 0.5 * v_loss_max.mean()
    else:
        v_loss = 0.5 * ((new_value - returns) ** 2).mean()
    return pg_loss, v_loss, approx_kl, clipfrac


# update
def ppo_update(
    model: ActorCritic,
    optimizer: torch.optim.Optimizer,
    rollout: Rollout,
    cfg: PPOConfig,
    ent_coef: float,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Train `model` for ``cfg.epochs`` passes of shuffled minibatches over the live samples.

    KL early stop: before each gradient step the approx KL of the current policy against the
    rollout policy is measured on the minibatch; when it exceeds ``cfg.target_kl`` that
    minibatch's step is *not* applied and the whole update stops (the first minibatch always
    steps, its KL being 0). `generator` seeds the shuffling (global RNG when None).

    Returns float stats: ``losses/{policy,value,entropy,clipfrac}`` (means over applied
    minibatches), ``losses/approx_kl`` (the last measured), ``losses/explained_variance``
    (rollout values vs returns), ``charts/std`` (mean policy std after the update),
    ``losses/epochs_done`` (applied minibatches / minibatches per epoch, fractional).
    """
    advantages, returns = compute_gae(
        rollout.rewards,
        rollout.values,
        rollout.terminated,
        rollout.live,
        rollout.last_value,
        cfg.gamma,
        cfg.gae_lambda,
    )

    # flatten the live samples
    live = rollout.live.reshape(-1)  # [T * M]
    b_obs = {k: v.reshape(-1, *v.shape[2:])[live] for k, v in rollout.obs.items()}
    b_actions = rollout.actions.reshape(-1, rollout.actions.shape[-1])[live]  # [S, A]
    b_logprobs = rollout.logprobs.reshape(-1)[live]
    b_values = rollout.values.reshape(-1)[live]
    b_advantages = advantages.reshape(-1)[live]
    b_returns = returns.reshape(-1)[live]
    num_samples = b_values.shape[0]
    mb_per_epoch = max(1, math.ceil(num_samples / cfg.minibatch_size))

    device = b_values.device
    totals = torch.zeros(4, device=device)  # policy, value, entropy, clipfrac
    approx_kl = torch.zeros((), device=device)
    applied = 0
    stop = num_samples == 0
    for _epoch in range(cfg.epochs):
        if stop:
            break
        gen_device = generator.device if generator is not None else device
        perm = torch.randperm(num_samples, generator=generator, device=gen_device).to(device)
        for start in range(0, num_samples, cfg.minibatch_size):
            mb = perm[start : start + cfg.minibatch_size]
            mb_obs = {k: v[mb] for k, v in b_obs.items()}
            new_logprob, entropy, new_value = model.evaluate(mb_obs, b_actions[mb])

            mb_adv = b_advantages[mb]
            if cfg.norm_adv and mb.numel() > 1:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)

            pg_loss, v_loss, approx_kl, clipfrac = ppo_losses(
                new_logprob,
                b_logprobs[mb],
                mb_adv,
                new_value,
                b_values[mb],
                b_returns[mb],
                cfg.clip_coef,
                cfg.clip_vloss,
            )
            # KL early stop (one host sync per minibatch)
            if approx_kl.item() > cfg.target_kl:
                stop = True
                break

            # entropy bonus
            entropy_loss = entropy.mean()
            loss = pg_loss - ent_coef * entropy_loss + cfg.vf_coef * v_loss

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()

            totals += torch.stack([pg_loss, v_loss, entropy_loss, clipfrac]).detach()
            applied += 1

    # explained variance of the rollout values
    var_y = b_returns.var() if num_samples > 1 else torch.zeros((), device=device)
    explained_var = 1 - (b_returns - b_values).var() / var_y if var_y > 0 else torch.tensor(0.0)
    means = (totals / max(applied, 1)).tolist()
    return {
        "losses/policy": means[0],
        "losses/value": means[1],
        "losses/entropy": means[2],
        "losses/approx_kl": float(approx_kl),
        "losses/clipfrac": means[3],
        "losses/explained_variance": float(explained_var),
        "charts/std": float(model.log_std.detach().exp().mean()),
        "losses/epochs_done": applied / mb_per_epoch,
    }
