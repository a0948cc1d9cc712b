"""Experiments built from the parts: the CPU quickstart and the ablation driver."""
