"""Studies built on the machinery: optimization runs, sensitivity, step size, calibration, bench."""
