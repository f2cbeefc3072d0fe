"""Reinforcement learning: actor-critic models, rollout storage, PPO, and its runner."""
