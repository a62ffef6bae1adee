"""Perception: Bayesian ERFNet, MC-dropout inference, the model registry; imports no room."""
