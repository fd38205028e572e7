"""Measurements → calibration files: world frame, mount offsets, twin identification."""
