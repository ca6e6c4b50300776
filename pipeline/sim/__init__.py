"""Simulated rigs: the Exudyn flexible arm of seed 001 (and, later, the pinocchio iiwa of seed 000)."""
