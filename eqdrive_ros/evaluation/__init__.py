"""Offline evaluation: EqDrive and baselines scored on the same scenes."""
