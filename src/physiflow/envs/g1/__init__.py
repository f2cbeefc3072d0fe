"""The Unitree G1 humanoid in MuJoCo: robot model, batched physics, and tasks."""
