"""Simulators. Each is one module with the same runner contract (see ``vla0.sim.results``)."""
