"""The memory a run would need, estimated before anything is allocated, and the refusal of a
run that cannot fit (one ``error:`` line naming the keys that drive the largest part)."""

from __future__ import annotations

import os

from crowdexp.errors import ConfigError

LAYER_KEYS = ("proprio_layers", "neighbour_layers", "common_layers", "ray_layers")
GB = 1e9


# Calibrated on peak RSS over the RSS after imports (one CPU thread, 5 steps after a reset;
# tests/test_memory_estimate.py): a fixed first-use cost, a cost per agent, and per pair or
# per neighbour where the dense [B, N, N + P] searches or the cell lists run.
# The first-use cost is what differs most between machines: circle12 at B = 64 peaked at 33.7 MB
# on one and 17.3-18.3 MB on another (the same torch); 22 MB keeps both within the factor of two.
SIM_OVERHEAD = 22e6  # allocator pools and first-use buffers of torch (measured 16-38 MB)
AGENT_BYTES = 2_000  # state, physics through cell lists, rewards (measured 1.75-1.85 kB)
PAIR_BYTES = 64  # per agent pair of a dense search (16 float32 temporaries)
KNN_GRID_BYTES = 400  # per agent and neighbour through cell lists (measured ~3.8 kB at K = 10)
RAY_BYTES = 100  # per agent and ray
RAY_PAIR_BYTES = 60  # per agent and disc (or wall) a ray fan is tested against


def sim_bytes(batch: int, agents: int, pillars: int = 0, k: int = 0, rays: int = 0,
              segments: int = 4, ray_agents: bool = True) -> float:  # fmt: skip
    """Peak bytes of a simulator reset and step (float32, temporaries included), within a
    factor of two of the measured peak from 12 to 10,000 agents with agent perception or none
    (tests/test_memory_estimate); a ray fan is over-estimated, up to 3.3 times at 1,000 agents.

    Dense searches (``[B, N, N + P]``) run below :data:`crowdexp.sim.spatial.PAIRS_GRID_MIN`
    (contacts, layouts) and :data:`~crowdexp.sim.spatial.KNN_GRID_MIN` agents (K nearest);
    above them cell lists cost per agent (and per neighbour). ``rays``: rays per agent (one
    decision), cast at the agents' discs (``ray_agents``, perception ``rays``) or at pillars and
    walls only (``hybrid``).
    """
    from crowdexp.sim.spatial import KNN_GRID_MIN, PAIRS_GRID_MIN

    a, m = batch * agents, agents + pillars
    total = SIM_OVERHEAD + a * AGENT_BYTES
    if agents < PAIRS_GRID_MIN:
        total += a * m * PAIR_BYTES + batch * m * m * 16  # contacts, layout sampling
    if k:
        total += a * m * PAIR_BYTES if agents < KNN_GRID_MIN else a * k * KNN_GRID_BYTES
    if rays:
        discs = m if ray_agents else pillars
        total += a * rays * RAY_BYTES + a * (discs + segments) * RAY_PAIR_BYTES
    return float(total)


def estimate_bytes(cfg) -> dict[str, float]:
    """Peak bytes of a training run, per part: ``sim``, ``rollout``, ``values``, ``update``;
    within a factor of two of the measured peak RSS of training circle12 (8 environments),
    crowd1000 and crowd10000 (tests/test_memory_estimate.py)."""
    s, p, m, ppo = cfg.scenario, cfg.perception, cfg.model, cfg.ppo
    pillars = getattr(s, "pillars", 0)
    k = getattr(p, "k_neighbours", 0)
    rays = getattr(p, "n_rays", 0)
    r = rays * getattr(p, "stack", 1)
    obs = 8 + 5 * k + r  # floats per agent and step: self, neighbours (+ mask), rays
    samples = cfg.max_steps * ppo.num_envs * s.n_agents
    width = max(max(getattr(m, name)) for name in LAYER_KEYS)
    depth = sum(len(getattr(m, name)) for name in LAYER_KEYS)
    minibatch = min(ppo.minibatch_size, samples)
    return {
        "sim": sim_bytes(
            ppo.num_envs, s.n_agents, pillars, k, rays, ray_agents=p.kind == "rays"
        ),  # fmt: skip
        "rollout": samples * (obs + 16) * 4.0 * 2,  # the buffer and its flattened live copy
        # the values of every visited observation in one pass (crowdexp.rl.ppo.collect_rollout):
        # [samples, K + 1, width] (the factors 1.5 and 1.25 are fitted to the measured peaks)
        "values": samples * (k + 1) * width * 4.0 * 1.5,
        # activations, kept for backward: [minibatch, K + 1, width] per layer
        "update": minibatch * (k + 1) * width * depth * 4.0 * 1.25,
    }


_KEYS_OF_PART = {
    "sim": "ppo.num_envs={num_envs}, scenario.n_agents={n}, scenario.pillars={pillars}",
    "rollout": "max_steps={max_steps}, ppo.num_envs={num_envs}, scenario.n_agents={n}, "
    "perception.k_neighbours={k}",
    "values": "max_steps={max_steps}, ppo.num_envs={num_envs}, scenario.n_agents={n}, "
    "perception.k_neighbours={k}, model widths up to {w}",
    "update": "ppo.minibatch_size={mb}, perception.k_neighbours={k}, model widths up to {w}",
}


def memory_limit(device: str = "cpu") -> float:
    """Bytes a run may plan to use: 90 % of the device's (or this machine's) memory."""
    if device.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            return 0.9 * torch.cuda.get_device_properties(torch.device(device)).total_memory
    try:
        return 0.9 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 64 * GB


def check_memory(cfg) -> None:
    """Refuse, before allocating anything, a run whose estimate exceeds the memory limit."""
    parts = estimate_bytes(cfg)
    total, limit = sum(parts.values()), memory_limit(cfg.device)
    if total <= limit:
        return
    worst = max(parts, key=parts.get)
    s, p, ppo = cfg.scenario, cfg.perception, cfg.ppo
    keys = _KEYS_OF_PART[worst].format(
        num_envs=ppo.num_envs, n=s.n_agents, pillars=getattr(s, "pillars", 0),
        max_steps=cfg.max_steps, k=getattr(p, "k_neighbours", 0), mb=ppo.minibatch_size,
        w=max(max(getattr(cfg.model, name)) for name in LAYER_KEYS),
    )  # fmt: skip
    raise ConfigError(
        f"{keys}: the run would need about {total / GB:.1f} GB ({worst} {parts[worst] / GB:.1f} "
        f"GB); allowed: at most {limit / GB:.1f} GB (90 % of {cfg.device} memory)"
    )
