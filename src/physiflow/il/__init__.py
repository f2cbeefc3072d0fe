"""Imitation learning: datasets, recording, behaviour cloning, distillation."""
