"""physiflow: humanoid robot learning — imitation learning, PPO, VLA models, and the
triple-system hierarchy — as one tested stack that runs on a laptop CPU."""

__version__ = "0.1.0"
