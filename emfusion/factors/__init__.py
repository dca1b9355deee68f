"""GTSAM factors: dipole field, motion limits, dock heave, depth (see issue: GTSAM fusion)."""
