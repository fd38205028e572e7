"""The MuJoCo twin behind the hardware's own boundaries (CAN firmware, Franka server)."""
