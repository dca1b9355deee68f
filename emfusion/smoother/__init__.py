"""Graph building, online iSAM2 fusion and batch smoothing (docs/method.md)."""
