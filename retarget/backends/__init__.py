"""Batched rollout backends behind one interface: MuJoCo CPU and MuJoCo Warp."""
