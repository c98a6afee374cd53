"""crowdexp: a batched crowd simulator and shared-parameter PPO for reinforcement-learned crowds."""

__version__ = "0.1.0"
