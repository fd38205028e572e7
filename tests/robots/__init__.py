"""Robots defined by tests only (they prove the registry's seam)."""
