"""Checkpoints, logging, seeding and plotting shared by every trainer."""
