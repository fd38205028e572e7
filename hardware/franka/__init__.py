"""Franka arm driver on pylibfranka's API shape."""
