"""Error-state EKF: the conventional-fusion peer of the smoother (same inputs, same model)."""
