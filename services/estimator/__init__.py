"""Estimator service: per-frame body pose T_WB from tag detections (thesis methods + multitag)."""
