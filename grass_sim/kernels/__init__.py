"""Warp kernels of the simulator (they import only Warp and each other)."""
