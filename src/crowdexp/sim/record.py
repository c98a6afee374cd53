"""Record one episode of one environment of a batch, as numpy arrays (for pictures and files)."""

from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def record_episode(env, policy, seed: int = 0, env_index: int = 0) -> dict[str, np.ndarray]:
    """Run one episode of every environment with ``policy(obs) -> action [B, N, 2]``; keep one.

    Stops at ``max_steps`` or once every agent of ``env_index`` is done. Returns: pos
    ``[T+1, N, 2]``, heading and done ``[T+1, N]``, reward ``[T, N]``, goal and goal_half ``[N, 2]``
    (goal_half as the simulator holds it: the region's half size plus the agent radius), boxes
    ``[M, 4]``, walls ``[W, 4]``, pillars ``[P, 2]``, world_half (0-dim).
    """
    obs = env.reset(seed)
    s, e = env.state, env_index
    pos, heading, done, reward = [s.pos[e].clone()], [s.heading[e].clone()], [s.done[e]], []
    while s.t < env.max_steps and not bool(s.done[e].all()):
        obs, r, d, _ = env.step(policy(obs))
        pos.append(s.pos[e].clone())
        heading.append(s.heading[e].clone())
        done.append(d[e].clone())
        reward.append(r[e].clone())
    return {
        "pos": torch.stack(pos).cpu().numpy(),
        "heading": torch.stack(heading).cpu().numpy(),
        "done": torch.stack(done).cpu().numpy(),
        "reward": torch.stack(reward).cpu().numpy() if reward else np.zeros((0, env.num_agents)),
        "goal": s.goal[e].cpu().numpy(),
        "goal_half": s.goal_half[e].cpu().numpy(),
        "boxes": env.boxes.cpu().numpy(),
        "walls": env.walls.cpu().numpy(),
        "world_half": np.asarray(env.world_half),
        "pillars": s.pillars[e].cpu().numpy(),
    }
