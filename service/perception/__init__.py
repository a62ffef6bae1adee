"""Perception: Bayesian ERFNet, MC-dropout inference and the per-area model registry."""
