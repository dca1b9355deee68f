"""Graph building, online iSAM2 fusion and batch smoothing (see issue: GTSAM fusion)."""
