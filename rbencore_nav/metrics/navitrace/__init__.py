"""The NaviTrace score: presets, trace parsing, geometry (DTW, penalties), aggregation, and the full-image
reference implementation used as parity oracle."""
