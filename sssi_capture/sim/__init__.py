"""Simulation: a scene seen through a shaking camera (``scene``), the simulated camera
driver built on it (``camera``), and bursts written to disk with their truths (``burst``)."""
