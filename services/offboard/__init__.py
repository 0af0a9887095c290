"""Offboard: the seed's square / step trajectories (quintic segments) as Setpoint messages."""
