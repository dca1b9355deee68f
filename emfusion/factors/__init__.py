"""GTSAM factors: dipole field, motion limits, dock heave, depth (docs/method.md)."""
