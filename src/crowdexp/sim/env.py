"""The batched crowd environment: B independent environments of N agents as torch tensors.

``reset(seed) -> obs`` and ``step(action [B, N, 2]) -> (obs, reward [B, N], done [B, N], info)``.
One decision = 10 substeps of integrate -> project contacts -> goal test, with the action held.
All agents of an environment reset together; the episode ends after ``max_steps`` decisions.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import torch

from crowdexp.params import COUNT_MAX, SEED, STEPS, Int
from crowdexp.sim.dynamics import Dynamics, make_dynamics
from crowdexp.sim.observations import Observer, Perception, make_perception
from crowdexp.sim.physics import EPS, ContactSolver, const, find_candidates, sq
from crowdexp.sim.reward import Outcome, RewardConfig, make_reward
from crowdexp.sim.scenarios import Scenario
from crowdexp.sim.world import DT, RADIUS, SUBSTEPS, T_MAX, V_MAX, H, world_segments

# How much closer two bodies can get during one decision: both walk at most V_MAX * DT, and
# projections can push a little further; contacts beyond this reach are never missed.
REACH = 3 * V_MAX * DT
# Crowds up to this many agents (B * N) integrate a decision ahead of its contact tests when
# they have agent pairs only (see advance); larger ones have contacts somewhere in most substeps.
SPECULATE_MAX_AGENTS = 256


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


@dataclass(frozen=True)
class World:
    """What a decision moves through: the action model, the wall segments ``[S, 4]``, the
    Whittle coefficients ``e_s`` [J/(kg s)] and ``e_w`` [J s/(kg m^2)] and the most Jacobi rounds
    of the contact projection per substep."""

    dynamics: Dynamics
    segments: torch.Tensor
    e_s: float
    e_w: float
    max_contact_rounds: int = 20


@dataclass(frozen=True)
class Motion:
    """What one decision did, per agent ``[B, N]``, summed over the substeps while live:
    contacts, energy [J/kg], path [m] and time walked [s]; and the arrival time [s] (0 unless the
    agent arrived during this decision)."""

    contacts: torch.Tensor
    energy: torch.Tensor
    path: torch.Tensor
    walked: torch.Tensor
    arrival_time: torch.Tensor


class CrowdEnv:
    """Batched crowd simulator (SPEC sections 1-7).

    Args:
        scenario: where agents start and where they go.
        dynamics: action model: a name (``cart_vel``, ``cart_acc``, ``polar_vel``,
            ``polar_acc``), its config, or a built :class:`Dynamics`.
        num_envs: B, independent environments stepped together.
        reward: the reward: its config (default: the SPEC reward) or a reward object.
        perception: perception model (SPEC section 5): a name (``agents``, ``rays``,
            ``hybrid``; default parameters), its config (``RaysConfig(n_rays=9)``) or a built
            :class:`~crowdexp.sim.observations.Perception`.
        frame: reference frame of the observations (``absolute``, ``relative``, ``egocentric``).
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
        perception: str | object | Perception | None = "agents",
        frame: str = "egocentric",
        max_steps: int = T_MAX,
        device: str | torch.device = "cpu",
        seed: int = 0,
        max_contact_rounds: int = 20,
        check_actions: bool = True,
    ):
        arguments = (
            ("num_envs", num_envs, Int(ge=1, le=COUNT_MAX)),
            ("max_steps", max_steps, Int(**STEPS)),
            ("seed", seed, Int(**SEED)),
            ("max_contact_rounds", max_contact_rounds, Int(ge=1, le=10_000)),
        )
        checked = []
        for key, value, rule in arguments:  # the numbers' contracts, as on the command line
            if isinstance(value, numbers.Integral) and not isinstance(value, bool):
                value = int(value)  # a NumPy integer is one
            rule.check(key, value)
            checked.append(value)
        num_envs, max_steps, seed, max_contact_rounds = checked
        self.scenario = scenario
        # moves the goals after every decision (a scenario whose goals move, e.g. the ring)
        self.update_goals = getattr(scenario, "update_goals", None)
        self.dynamics = dynamics if isinstance(dynamics, Dynamics) else make_dynamics(dynamics)
        self.num_envs, self.num_agents, self.max_steps = num_envs, scenario.n_agents, max_steps
        self.reward = make_reward(reward)
        self.device = torch.device(device)
        self.boxes = scenario.boxes()
        self.walls = scenario.walls()  # free wall segments [W, 4]
        self.world_half = scenario.world_half  # the world is [-world_half, world_half]^2
        self.segments = world_segments(self.boxes, self.world_half, self.walls).to(self.device)
        self.max_contact_rounds = max_contact_rounds
        self.check_actions = check_actions  # reject non-finite actions in step (one host sync)
        self.generator = torch.Generator().manual_seed(seed)
        self.observer = Observer(frame, make_perception(perception), self)
        self.observation_shapes = self.observer.shapes
        self.state: State | None = None

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None) -> dict[str, torch.Tensor]:
        """Sample new layouts for every environment; returns the first observation."""
        if seed is not None:
            self.generator.manual_seed(seed)
        lay = self.scenario.sample(self.num_envs, self.generator)
        lay = {k: v.to(self.device, torch.float32) for k, v in vars(lay).items()}
        self.num_agents = lay["start"].shape[1]  # the ring draws N per reset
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
        # episode totals [T, B, N], one row per name, updated with one add per step; _totals
        # holds the rows as views by name
        names = (*self.reward.term_names, "reward", "path", "walked", "time_to_goal")
        self._total = zeros.new_zeros(len(names), *zeros.shape)
        self._totals = dict(zip(names, self._total.unbind(0), strict=True))
        self.observer.reset(self.state)
        return self.observer.observe(self.state)

    # ------------------------------------------------------------------- step
    def step(self, action: torch.Tensor):
        """Advance one decision (10 substeps) with ``action [B, N, 2]`` held.

        Returns obs (dict of ``[B, N, ...]``), reward ``[B, N]``, done ``[B, N]`` (goal reached,
        at this step or before) and info: ``terms`` (unweighted reward terms ``[B, N]``),
        ``t`` and ``episode_over``.
        """
        self._check_action(action)
        s, rw = self.state, self.reward
        live0 = ~s.done
        dist0 = (s.goal - s.pos).norm(dim=-1)
        world = World(self.dynamics, self.segments, rw.e_s, rw.e_w, self.max_contact_rounds)
        after, m = advance(s, self.dynamics.command(action), world)
        vars(s).update(vars(after))  # env.state stays one object for the episode: callers hold it
        arrived = (s.done & live0).to(s.pos.dtype)
        progress = dist0 - (s.goal - s.pos).norm(dim=-1)
        mean_speed = m.path / m.walked.clamp_min(H)  # speed after physics, over the decision
        outcome = Outcome(arrived, progress, mean_speed, m.contacts, m.energy, live0, s)
        reward, terms = rw(outcome)
        reward = reward * live0
        per_step = [terms[name] for name in rw.term_names]  # in the order of _total's rows
        self._total += torch.stack([*per_step, reward, m.path, m.walked, m.arrival_time])
        if self.update_goals is not None:
            self.update_goals(s)
        obs = self.observer.observe(s)
        info = {"terms": terms, "t": s.t, "episode_over": s.t >= self.max_steps}
        return obs, reward, s.done, info

    def _check_action(self, action) -> None:
        """ValueError on a step before reset, an action that is not a ``[B, N, 2]`` float
        tensor, or (``check_actions``) one with NaN or inf, which would spread through the state
        into the neighbours' observations."""
        if self.state is None:
            raise ValueError("CrowdEnv.step before reset(): call env.reset(seed) first")
        want = (self.num_envs, self.num_agents, 2)
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != want:
            got = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
            raise ValueError(f"CrowdEnv.step: action has shape {got}; expected [B, N, 2] = {want}")
        if not action.is_floating_point():
            raise ValueError(f"CrowdEnv.step: action dtype {action.dtype}; expected a float tensor")
        # one reduction and one host sync: the sum is finite unless a value is NaN or inf (or
        # finite values overflow it, which the exact test below then clears)
        if self.check_actions and not math.isfinite(action.sum().item()):
            if bool(torch.isfinite(action).all()):
                return
            bad = (~torch.isfinite(action)).any(-1).nonzero()[0].tolist()
            raise ValueError(
                f"CrowdEnv.step: non-finite action (NaN or inf), first at env {bad[0]}, agent "
                f"{bad[1]}; CrowdEnv(check_actions=False) skips this check"
            )

    # ---------------------------------------------------------------- metrics
    def energy_lower_bound(self) -> torch.Tensor:
        """Straight-line energy of each agent walking alone at 1.33 m/s [J/kg], ``[B, N]``.

        distance (start to the enlarged goal region) * 2 sqrt(e_s e_w) (SPEC section 7).
        """
        s, rw = self.state, self.reward
        gap = ((s.start - s.goal).abs() - s.goal_half).clamp_min(0).norm(dim=-1)
        return gap * 2 * math.sqrt(rw.e_s * rw.e_w)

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
        for name in self.reward.term_names:
            out[f"total_{name}"] = tot[name].mean(-1)
        return out


def advance(state: State, cmd: torch.Tensor, world: World) -> tuple[State, Motion]:
    """One decision: ``SUBSTEPS`` x (dynamics -> integrate -> contacts -> goal test).

    A pure function: ``state`` (not changed) and the held command ``cmd [B, N, 2]`` (the
    dynamics' squashed action) -> the state after the decision (new pos, vel, heading wrapped to
    (-pi, pi], speed, done, t + 1; goals, starts and pillars shared) and its :class:`Motion`.
    Done agents are frozen: they do not move, take no part in contacts and leave the decision
    with zero velocity; the plan still runs for them (a polar model turns their heading, and
    polar_acc's speed becomes 0), and other models leave their heading and speed as they come.

    Speed: positions live in one flat complex buffer ``X [SUBSTEPS + 1, B * N]`` (x + iy), the
    dynamics plan the substeps' velocities up front (:meth:`Dynamics.plan`), the contact
    projection reuses the decision's candidate lists (:class:`ContactSolver`), and energy and
    path are computed from the displacements once per decision. Host syncs: whether anyone can
    reach its goal box this decision; then, if so, the goal test of each substep (an arrival
    updates the live masks); and the solver's stopping tests.

    Small crowds (``B * N <= SPECULATE_MAX_AGENTS``) whose candidate lists hold agent pairs
    only, with a repeatable plan, first integrate the whole decision and test all substeps at
    once (one sync) for a possible contact (:meth:`ContactSolver.may_touch`) and an arrival; the
    substep loop then starts at the first of them (most decisions of a sparse crowd have none).
    The results are the same bit for bit.
    """
    dyn, pos, done = world.dynamics, state.pos, state.done
    goal, goal_half = state.goal, state.goal_half
    t0 = state.t * SUBSTEPS * H
    b, n = done.shape
    bn, k_sub = b * n, SUBSTEPS
    live0 = ~done
    cand = find_candidates(pos, live0, world.segments, state.pillars, RADIUS, REACH)
    live_flat = live0.reshape(-1)
    alive = torch.where(live_flat, const(1.0, pos), const(0.0, pos))  # [B * N] 1: live
    solver = ContactSolver(cand, alive, RADIUS, max_rounds=world.max_contact_rounds,
                           lists_alive=True)  # fmt: skip
    plan = dyn.plan(cmd, state.vel, state.heading, state.speed, k_sub)
    x_all = torch.empty(k_sub + 1, bn, dtype=_complex_of(pos.dtype), device=pos.device)
    x_all[0] = torch.view_as_complex(pos.reshape(-1, 2).contiguous())
    h, inv_h = const(H, alive), const(1 / H, x_all)  # 0-dim constants: faster than floats
    h_step, no_step = const(H, x_all), const(0.0, x_all)
    step = torch.where(live_flat, h_step, no_step)  # [B * N] seconds walked per substep
    # goal boxes enlarged by nothing (goal_half already holds the radius); empty once done
    live_box, inf = live0[..., None], const(math.inf, pos)
    lo = torch.where(live_box, goal - goal_half, inf).reshape(-1, 2)
    hi = torch.where(live_box, goal + goal_half, inf).reshape(-1, 2)
    rows = x_all.unbind(0)
    goal_test = None  # whether the goal test runs (someone can reach its goal box); when needed
    k_first = 0  # the first substep that the loop below runs
    if plan.repeatable and not solver.n_statics and bn <= SPECULATE_MAX_AGENTS:
        # Small crowds with agent pairs only: integrate the whole decision first, then look for
        # contacts and arrivals in all substeps at once. The substeps before the first one with
        # either are final (their projection changes nothing and nobody leaves); the loop below
        # runs from there on, as if these substeps had gone through it.
        v_after = None
        for k in range(k_sub):
            x = torch.addcmul(rows[k], plan.velocity(k, v_after), step, out=rows[k + 1])
            if plan.needs_vel:
                v_after = (x - rows[k]) * inv_h
        xs = x_all[1:]  # [K, B * N] before any projection
        xs_real = torch.view_as_real(xs)  # [K, B * N, 2]
        # someone inside its goal box (the goal test below: clamping leaves it where it is)
        arrive = ((torch.clamp(xs_real, lo, hi) - xs_real) == 0).all(-1).any(-1)  # [K]
        touch = solver.may_touch(xs) if solver.n_pairs else torch.zeros_like(arrive)  # [K]
        flags = torch.stack([touch, arrive], 1).tolist()  # one host sync
        if any(a for _, a in flags):
            goal_test = _can_reach_goal(pos, lo, hi, rows[0])
        k_first = next(
            (k for k, (t, a) in enumerate(flags) if t or (a and goal_test)), k_sub
        )  # fmt: skip
    if k_first < k_sub and goal_test is None:
        goal_test = _can_reach_goal(pos, lo, hi, rows[0])
    n_live = None  # [B * N] substeps walked, where someone arrived during this decision
    # velocity after collisions of the previous substep (carried models)
    v_after = (rows[k_first] - rows[k_first - 1]) * inv_h if k_first and plan.needs_vel else None
    for k in range(k_first, k_sub):
        x = torch.addcmul(rows[k], plan.velocity(k, v_after), step, out=rows[k + 1])
        solver.solve(x)
        if plan.needs_vel:
            v_after = (x - rows[k]) * inv_h
        if not goal_test:
            continue
        gap = torch.view_as_complex(torch.clamp(torch.view_as_real(x), lo, hi)) - x  # 0: inside
        if torch.count_nonzero(gap).item() < bn:  # someone arrived: leaves the world
            arrived = gap == 0
            if n_live is None:
                n_live = alive * k_sub
            n_live = n_live.masked_fill(arrived, k + 1)
            alive = alive.masked_fill(arrived, 0.0)
            step = step.masked_fill(arrived, 0.0)
            lo = lo.masked_fill(arrived[:, None], math.inf)
            hi = hi.masked_fill(arrived[:, None], math.inf)
            solver.set_alive(alive)
    # per decision: velocities, energy, path from the displacements [K, B * N]
    disp = x_all[1:] - x_all[:-1]
    disp_sq = sq(disp) * const(1 / H**2, alive)  # squared speed [K, B * N]
    vel_c = disp[-1] * inv_h
    heading, speed = plan.finish(vel_c)
    speed_sq = disp_sq.sum(0)
    if n_live is None:  # nobody arrived: the agents live at the start walked every substep
        walked = alive * const(k_sub * H, alive)
        path = (disp_sq + const(EPS, alive)).sqrt_().sum(0) * (alive * h)
        arrival_time = torch.zeros_like(alive)
    else:
        walked = n_live * H
        k_idx = torch.arange(k_sub, device=pos.device, dtype=pos.dtype)
        walking = (k_idx[:, None] < n_live).to(pos.dtype)  # [K, B * N]
        path = ((disp_sq + EPS).sqrt_() * walking).sum(0) * H
        arrived_now = live0.reshape(-1) & (alive <= 0)
        arrival_time = torch.where(arrived_now, t0 + n_live * H, 0.0)
    energy = walked * const(world.e_s, walked) + speed_sq * const(world.e_w * H, walked)
    contacts = solver.contacts(bn)
    vel = torch.view_as_real(vel_c).view(b, n, 2)
    pos = torch.view_as_real(x_all[-1]).view(b, n, 2)
    done = (alive <= 0).view(b, n)
    if not dyn.polar:  # holonomic agents face their velocity
        moving = (vel * vel).sum(-1) > 1e-12
        heading = torch.where(moving, torch.atan2(vel[..., 1], vel[..., 0]), heading)
    after = dataclasses.replace(state, pos=pos, vel=vel, heading=_wrap(heading), speed=speed,
                                done=done, t=state.t + 1)  # fmt: skip
    motion = (contacts, energy, path, walked, arrival_time)
    return after, Motion(*(t.view(b, n) for t in motion))


def _can_reach_goal(pos, lo, hi, x0) -> bool:
    """Whether an agent is within ``REACH`` of its goal box ``[lo, hi]`` ``[B * N, 2]`` (one host
    sync): the goal test runs only then. pos ``[B, N, 2]``, x0 the same as complex ``[B * N]``."""
    gap = torch.view_as_complex(torch.clamp(pos.reshape(-1, 2), lo, hi)) - x0
    return bool((sq(gap) <= REACH**2).any())


def _complex_of(dtype: torch.dtype) -> torch.dtype:
    return torch.complex128 if dtype == torch.float64 else torch.complex64


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Wrap to (-pi, pi]."""
    pi = const(math.pi, angle)
    return torch.remainder(angle + pi, const(2 * math.pi, angle)) - pi
