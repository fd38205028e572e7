"""Versioned file formats: demo, kinematic reference, episode, execution log."""
