"""Self-calibration of the beacon and magnetometer: CRLB, observability, batch calibration."""
