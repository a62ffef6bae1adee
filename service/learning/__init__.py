"""Learning: Lightning module, data, fit, evaluate, datasets, history; imports core, perception."""
