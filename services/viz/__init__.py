"""services/viz: a live Rerun view of the tag map, the camera, per-tag candidates and trajectories."""
