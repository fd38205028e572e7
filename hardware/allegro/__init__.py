"""Allegro Hand v4 over CAN: protocol codec, driver with the host position loop."""
