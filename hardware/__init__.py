"""Episode → motion: Allegro CAN driver, Franka driver, the MuJoCo twin, streaming, safety."""
