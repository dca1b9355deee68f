"""The paper's Levenberg-Marquardt positioning (Algorithm 2), kept as the baseline."""
