"""Open-loop planning metrics: L2 and collision arrays (UniAD / ST-P3 presets), occupancy rasters, and the
per-sample reference implementation used as parity oracle."""
