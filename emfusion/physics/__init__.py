"""Beacon physics: dipole and finite-loop fields of the coils, and the magnetometer model."""
