"""The batched crowd environment: B independent environments of N agents as torch tensors.

``reset(seed) -> obs`` and ``step(action [B, N, 2]) -> (obs, reward [B, N], done [B, N], info)``.
One decision = 10 substeps of integrate -> project contacts -> goal test, with the action held.
All agents of an environment reset together; the episode ends after ``max_steps`` decisions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from crowdexp.sim.dynamics import Dynamics, make_dynamics
from crowdexp.sim.observations import ObservationConfig, Observer
from crowdexp.sim.physics import EPS, find_candidates, resolve_contacts
from crowdexp.sim.reward import TERMS, RewardConfig, reward_terms
from crowdexp.sim.scenarios import Scenario
from crowdexp.sim.world import DT, RADIUS, SUBSTEPS, T_MAX, V_MAX, H, world_segments

# How much closer two bodies can get during one decision: both walk at most V_MAX * DT, and
# projections can push a little further; contacts beyond this reach are never missed.
REACH = 3 * V_MAX * DT


@dataclass
class State:
    """Simulator state. Shapes: pos, vel, goal, goal_half ``[B, N, 2]``; heading, speed, done
    ``[B, N]``; start ``[B, N, 2]``; pillars ``[B, P, 2]``; t decisions taken so far."""

    pos: torch.Tensor
    vel: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    goal: torch.Tensor
    goal_half: torch.Tensor
    start: torch.Tensor
    pillars: torch.Tensor
    done: torch.Tensor
    t: int = 0


class CrowdEnv:
    """Batched crowd simulator (SPEC sections 1-7).

    Args:
        scenario: where agents start and where they go.
        dynamics: action model name (``cart_vel``, ``cart_acc``, ``polar_vel``, ``polar_acc``).
        num_envs: B, independent environments stepped together.
        reward: reward coefficients.
        observation: frame and perception model (SPEC section 5).
        max_steps: decisions per episode (T_max).
        device: torch device for every tensor.
        seed: seed of the layout generator (``reset(seed)`` reseeds it).
        max_contact_rounds: most Jacobi rounds of the contact projection per substep.
    """

    def __init__(
        self,
        scenario: Scenario,
        dynamics: str | Dynamics = "polar_vel",
        num_envs: int = 1,
        reward: RewardConfig | None = None,
        observation: ObservationConfig | None = None,
        max_steps: int = T_MAX,
        device: str | torch.device = "cpu",
        seed: int = 0,
        max_contact_rounds: int = 20,
    ):
        self.scenario = scenario
        self.dynamics = make_dynamics(dynamics) if isinstance(dynamics, str) else dynamics
        self.num_envs, self.num_agents, self.max_steps = num_envs, scenario.n_agents, max_steps
        self.reward_cfg = reward or RewardConfig()
        self.device = torch.device(device)
        self.boxes = scenario.boxes()
        self.segments = world_segments(self.boxes).to(self.device)  # [S, 4]
        self.max_contact_rounds = max_contact_rounds
        self.generator = torch.Generator().manual_seed(seed)
        self.observer = Observer(observation or ObservationConfig(), self)
        self.observation_shapes = self.observer.shapes
        self.state: State | None = None

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None) -> dict[str, torch.Tensor]:
        """Sample new layouts for every environment; returns the first observation."""
        if seed is not None:
            self.generator.manual_seed(seed)
        lay = self.scenario.sample(self.num_envs, self.generator)
        lay = {k: v.to(self.device, torch.float32) for k, v in vars(lay).items()}
        zeros = torch.zeros(self.num_envs, self.num_agents, device=self.device)
        self.state = State(
            pos=lay["start"].clone(),
            vel=torch.zeros_like(lay["start"]),
            heading=lay["heading"],
            speed=zeros.clone(),
            goal=lay["goal"],
            goal_half=lay["goal_half"] + RADIUS,  # the agent's centre enters the enlarged region
            start=lay["start"],
            pillars=lay["pillars"],
            done=torch.zeros_like(zeros, dtype=torch.bool),
        )
        self._totals = {
            k: zeros.clone() for k in (*TERMS, "reward", "path", "walked", "time_to_goal")
        }
        self.observer.reset(self.state)
        return self.observer.observe(self.state)

    # ------------------------------------------------------------------- step
    def step(self, action: torch.Tensor):
        """Advance one decision (10 substeps) with ``action [B, N, 2]`` held.

        Returns obs (dict of ``[B, N, ...]``), reward ``[B, N]``, done ``[B, N]`` (goal reached,
        at this step or before) and info: ``terms`` (unweighted reward terms ``[B, N]``),
        ``t`` and ``episode_over``.
        """
        s, cfg = self.state, self.reward_cfg
        live0 = ~s.done
        dist0 = (s.goal - s.pos).norm(dim=-1)
        out = advance(
            self.dynamics, self.dynamics.command(action), s.pos, s.vel, s.heading, s.speed,
            s.done, s.goal, s.goal_half, s.pillars, self.segments,
            s.t * SUBSTEPS * H, cfg.e_s, cfg.e_w, self.max_contact_rounds,
        )  # fmt: skip
        pos, vel, heading, speed, done, contacts, energy, path, walked, arrival_time = out
        s.pos, s.vel, s.heading, s.speed = pos, vel, _wrap(heading), speed
        arrived = (done & live0).to(pos.dtype)
        s.done, s.t = done, s.t + 1
        progress = dist0 - (s.goal - pos).norm(dim=-1)
        mean_speed = path / walked.clamp_min(H)  # speed after physics, over the decision
        reward, terms = reward_terms(arrived, progress, mean_speed, contacts, energy, live0, cfg)
        reward = reward * live0
        for name, value in terms.items():
            self._totals[name] += value
        self._totals["reward"] += reward
        self._totals["path"] += path
        self._totals["walked"] += walked
        self._totals["time_to_goal"] += arrival_time
        obs = self.observer.observe(s)
        info = {"terms": terms, "t": s.t, "episode_over": s.t >= self.max_steps}
        return obs, reward, done, info

    # ---------------------------------------------------------------- metrics
    def energy_lower_bound(self) -> torch.Tensor:
        """Straight-line energy of each agent walking alone at 1.33 m/s [J/kg], ``[B, N]``.

        distance (start to the enlarged goal region) * 2 sqrt(e_s e_w) (SPEC section 7).
        """
        s, cfg = self.state, self.reward_cfg
        gap = ((s.start - s.goal).abs() - s.goal_half).clamp_min(0).norm(dim=-1)
        return gap * 2 * math.sqrt(cfg.e_s * cfg.e_w)

    def metrics(self) -> dict[str, torch.Tensor]:
        """Episode metrics so far, one value per environment ``[B]`` (mean over agents)."""
        tot, s = self._totals, self.state
        done = s.done.to(s.pos.dtype)
        n_done = done.sum(-1)
        bound = self.energy_lower_bound()
        out = {
            "reward": tot["reward"].mean(-1),
            "energy": tot["energy"].mean(-1),
            "energy_lower_bound": bound.mean(-1),
            "efficiency": tot["energy"].sum(-1) / bound.sum(-1).clamp_min(1e-9),
            "success_rate": done.mean(-1),
            "contacts_per_agent": tot["collision"].mean(-1),
            "mean_speed": tot["path"].sum(-1) / tot["walked"].sum(-1).clamp_min(1e-9),
            "path_length": tot["path"].mean(-1),
            "time_to_goal": torch.where(
                n_done > 0, tot["time_to_goal"].sum(-1) / n_done.clamp_min(1), torch.nan
            ),
        }
        for name in TERMS:
            out[f"total_{name}"] = tot[name].mean(-1)
        return out


def advance(
    dyn: Dynamics, cmd, pos, vel, heading, speed, done, goal, goal_half, pillars, segments,
    t0: float, e_s: float, e_w: float, max_contact_rounds: int,
):  # fmt: skip
    """One decision: ``SUBSTEPS`` x (dynamics -> integrate -> contacts -> goal test).

    A pure function of tensors (``[B, N, ...]``). Done agents are frozen (zero velocity) and take
    no part in contacts; their heading, speed and velocity are left as they come. Returns the new
    pos, vel, heading, speed, done and, summed over the substeps while live: contacts, energy
    [J/kg], path [m], time walked [s]; and the arrival time [s] (0 unless the agent arrived
    during this decision).
    """
    cand = find_candidates(pos, ~done, segments, pillars, RADIUS, REACH)
    zeros = torch.zeros_like(speed)
    contacts, energy, path, walked, arrival_time = zeros, zeros, zeros, zeros, zeros
    live_h = (~done).to(pos.dtype) * H  # [B, N] seconds walked per substep
    for k in range(SUBSTEPS):
        v_cmd, heading, speed = dyn.velocity(cmd, vel, heading, speed)
        new_pos, c = resolve_contacts(
            pos + v_cmd * live_h[..., None], live_h, cand, RADIUS, max_rounds=max_contact_rounds
        )
        vel = (new_pos - pos) * (1 / H)  # velocity after collisions; zero for done agents
        pos = new_pos
        if dyn.carries_velocity and dyn.polar:  # speed along the heading after collisions
            speed = (vel * torch.stack([heading.cos(), heading.sin()], -1)).sum(-1).clamp_min(0)
        sq = (vel * vel).sum(-1)
        energy = energy + (e_s + e_w * sq) * live_h
        path = path + (sq + EPS).sqrt() * live_h
        walked = walked + live_h
        contacts = contacts + c
        arrived = ((pos - goal).abs() <= goal_half).all(-1) & (live_h > 0)
        arrival_time = arrival_time.masked_fill(arrived, t0 + (k + 1) * H)
        live_h = live_h.masked_fill(arrived, 0.0)
    done = live_h == 0
    if not dyn.polar:  # holonomic agents face their velocity
        moving = (vel * vel).sum(-1) > 1e-12
        heading = torch.where(moving, torch.atan2(vel[..., 1], vel[..., 0]), heading)
    return pos, vel, heading, speed, done, contacts, energy, path, walked, arrival_time


def _unit(heading: torch.Tensor) -> torch.Tensor:
    return torch.stack([heading.cos(), heading.sin()], -1)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Wrap to (-pi, pi]."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
