"""Dive simulator faithful to the paper's tables: scenarios, sensors, camera, truth."""
