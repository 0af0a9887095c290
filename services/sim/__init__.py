"""Simulated multirotor and PX4-like autopilot speaking MAVLink (see README.md)."""
