"""A PettingZoo ``ParallelEnv`` over one environment (B = 1) of the batched :class:`CrowdEnv`.

One agent id per pedestrian (``agent_0`` ...). An agent that reaches its goal is terminated and
leaves ``agents`` after that step; when ``max_steps`` decisions have been taken, every remaining
agent is truncated. Observations are per-agent dicts of float32 numpy arrays with the keys and
shapes of :attr:`CrowdEnv.observation_shapes`.

Actions are 2 floats that the dynamics squash with tanh (SPEC section 3). The action space is the
finite box ``[-ACTION_BOUND, ACTION_BOUND]^2`` = [-5, 5]^2, so that clipping wrappers and
SuperSuit-style pipelines have a range to work with: tanh(5) = 0.99991, so inside the box every
command is reachable to within 0.01 % (a speed of 1.9998 of the 2 m/s maximum, 4.9995 of the
5 m/s^2 acceleration, 0.9999 of the 1 degree per substep turn; the radial tanh of the Cartesian
models reaches |u| = tanh(5) in every direction, since the disc of radius 5 lies in the box).
Clipping to the box therefore changes nothing material. The env itself does not clip: a value
outside the box is accepted and squashed as SPEC 3 says, exactly like the batched
:class:`CrowdEnv` that training uses.

:mod:`crowdexp.pettingzoo.crowd_v0` is the versioned PettingZoo entry point (``parallel_env``,
``env``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from crowdexp.errors import ConfigError
from crowdexp.sim.env import CrowdEnv
from crowdexp.sim.reward import RewardConfig
from crowdexp.sim.scenarios import Scenario, make_scenario
from crowdexp.sim.world import T_MAX


class ActionError(ValueError):
    """An action dict that :meth:`CrowdParallelEnv.step` cannot take (unknown or missing agents,
    a wrong shape, non-finite values)."""


ACTION_BOUND = 5.0  # the action box is [-5, 5]^2: tanh(5) = 0.99991 (see the module docstring)

# Value ranges of the observation entries (for the Box spaces), where the values are bounded:
# masks and ray features lie in [0, 1], the (cos, sin) heading of ``self`` in [-1, 1], and a
# perceived neighbour's offset (relative and egocentric frames) within the sight radius over
# POS_SCALE (entries without a perceived neighbour are 0). Positions, goal offsets and
# velocities are left unbounded: the physics does not bound them exactly.
_BOUNDS = {"neighbour_mask": (0.0, 1.0), "rays": (0.0, 1.0)}
_MARGIN = 1e-4  # float32 rounding of the scaled offsets


def _observation_space(shapes: dict[str, tuple[int, ...]], observer=None) -> spaces.Dict:
    boxes = {}
    for key, shape in shapes.items():
        low, high = _BOUNDS.get(key, (-np.inf, np.inf))
        low = np.full(shape, low, dtype=np.float32)
        high = np.full(shape, high, dtype=np.float32)
        if observer is not None and key == "self":  # heading (cos, sin)
            at = 4 if observer.frame == "absolute" else 2
            low[at : at + 2], high[at : at + 2] = -1.0, 1.0
        if observer is not None and key == "neighbours" and observer.frame != "absolute":
            from crowdexp.sim.observations import POS_SCALE

            reach = observer.cfg.sight_radius / POS_SCALE + _MARGIN
            low[:, :2], high[:, :2] = -reach, reach
        boxes[key] = spaces.Box(low, high, shape, dtype=np.float32)
    return spaces.Dict(boxes)


class CrowdParallelEnv(ParallelEnv):
    """PettingZoo parallel API for one crowd environment.

    Args:
        scenario: where agents start and where they go: a :class:`Scenario`, or a preset or
            scenario name for :func:`make_scenario` (``"circle12"``, any ``conf/scenario`` name).
        dynamics: action model name (``cart_vel``, ``cart_acc``, ``polar_vel``, ``polar_acc``).
        perception: perception model: a name (``agents``, ``rays``, ``hybrid``) or its config.
        frame: reference frame of the observations (default ``egocentric``).
        reward: reward coefficients (default SPEC section 6).
        max_steps: decisions per episode; remaining agents are truncated after it.
        seed: seed of the layout generator; ``reset(seed=...)`` reseeds it.
        render_mode: None or ``"rgb_array"`` (a picture of the scene as ``[H, W, 3]`` uint8).

    Actions lie in ``Box(-5, 5, (2,))`` (values outside are accepted and squashed, not clipped);
    the dict passed to :meth:`step` must hold one finite action of shape ``(2,)`` for each live
    agent (``env.agents``) and nothing else, else :class:`ActionError` (a ValueError) names
    the agent and what is wrong. ``max_steps`` >= 1.
    """

    metadata = {
        "name": "crowd_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 12,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: Scenario | str = "circle12",
        dynamics: str = "polar_vel",
        perception: str | object = "agents",
        frame: str = "egocentric",
        reward: RewardConfig | None = None,
        max_steps: int = T_MAX,
        seed: int = 0,
        render_mode: str | None = None,
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ConfigError(f"render_mode={render_mode!r} is not known; allowed: 'rgb_array'")
        if isinstance(scenario, str):
            scenario = make_scenario(scenario)
        self.env = CrowdEnv(
            scenario, dynamics, num_envs=1, reward=reward, perception=perception, frame=frame,
            max_steps=max_steps, seed=seed,
        )  # fmt: skip
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(scenario.n_agents)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        # one space object per agent, so that each can be seeded on its own
        self.observation_spaces = {
            a: _observation_space(self.env.observation_shapes, self.env.observer)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-ACTION_BOUND, ACTION_BOUND, (2,), dtype=np.float32)
            for a in self.possible_agents
        }

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ helpers
    def _split(self, obs: dict[str, torch.Tensor], agents: list[str]) -> dict[str, dict]:
        """Batched obs (``[1, N, ...]``) -> ``{agent: {key: float32 array}}``."""
        arrays = {k: v[0].to(torch.float32).cpu().numpy() for k, v in obs.items()}
        return {a: {k: x[self._index[a]] for k, x in arrays.items()} for a in agents}

    # --------------------------------------------------------------------- API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict], dict[str, dict]]:
        """Sample a new layout; returns (observations, infos) of every agent."""
        obs = self.env.reset(seed)
        self.agents = list(self.possible_agents)
        return self._split(obs, self.agents), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        """One decision for every live agent.

        Returns (observations, rewards, terminations, truncations, infos), keyed by the agents
        that were live before the step; ``infos[agent]`` holds the unweighted reward terms.
        """
        if not self.agents:
            return {}, {}, {}, {}, {}
        live = self.agents
        act = torch.as_tensor(self._actions(actions))
        obs, reward, done, info = self.env.step(act)
        idx = [self._index[a] for a in live]
        reward = reward[0, idx].tolist()
        done = done[0, idx].tolist()
        over = bool(info["episode_over"])
        terms = {k: v[0, idx].tolist() for k, v in info["terms"].items()}
        rewards = dict(zip(live, reward, strict=True))
        terminations = dict(zip(live, done, strict=True))
        truncations = {a: over and not d for a, d in zip(live, done, strict=True)}
        infos = {a: {k: v[j] for k, v in terms.items()} for j, a in enumerate(live)}
        observations = self._split(obs, live)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def _actions(self, actions: dict[str, Any]) -> np.ndarray:
        """``[1, N, 2]`` float32 from an action dict that covers exactly the live agents, each
        a finite array of shape ``(2,)``; :class:`ActionError` (a ValueError) otherwise."""
        if not isinstance(actions, Mapping):
            raise ActionError(f"step: actions must be a dict {{agent: action}}, got "
                              f"{type(actions).__name__}")  # fmt: skip
        live = set(self.agents)
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ActionError(
                f"step: unknown agent {unknown[0]!r}; agents are {self.possible_agents[0]!r} .. "
                f"{self.possible_agents[-1]!r}"
            )
        extra = [a for a in actions if a not in live]
        missing = [a for a in self.agents if a not in actions]
        if extra or missing:
            what = f"{extra[0]!r} is done" if extra else f"no action for {missing[0]!r}"
            raise ActionError(
                f"step: actions must cover exactly env.agents (the {len(live)} live agents): "
                f"{what}{f' (and {len(missing) - 1} more missing)' if len(missing) > 1 else ''}"
            )
        out = np.zeros((1, self.env.num_agents, 2), dtype=np.float32)
        for agent, a in actions.items():
            try:
                x = np.asarray(a, dtype=np.float32)
            except (TypeError, ValueError):
                raise ActionError(
                    f"step: action of {agent!r} is not numeric ({type(a).__name__}); allowed: "
                    "a float array of shape (2,)"
                ) from None
            if x.shape != (2,):
                raise ActionError(
                    f"step: action of {agent!r} has shape {x.shape}; allowed: shape (2,) "
                    "(action_space(agent))"
                )
            if not np.isfinite(x).all():
                raise ActionError(f"step: action of {agent!r} is not finite ({x.tolist()})")
            out[0, self._index[agent]] = x
        return out

    def render(self) -> np.ndarray | None:
        """``[H, W, 3]`` uint8 picture of the scene (render_mode ``"rgb_array"``), else None."""
        if self.render_mode != "rgb_array" or self.env.state is None:
            return None
        from crowdexp.viz.scene import render_rgb  # matplotlib only when asked for

        return render_rgb(self.env)

    def state(self) -> np.ndarray:
        """Global state: position, velocity, heading, goal and done of every agent ``[N, 8]``."""
        s = self.env.state
        parts = [s.pos[0], s.vel[0], s.heading[0, :, None], s.goal[0], s.done[0, :, None]]
        return torch.cat([p.to(torch.float32) for p in parts], -1).cpu().numpy()
