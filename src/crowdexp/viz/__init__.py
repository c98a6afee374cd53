"""Pictures of scenes, perception and trajectories (matplotlib, Agg)."""
