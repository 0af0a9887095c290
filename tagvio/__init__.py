"""tagvio: indoor localization for multirotors from a map of AprilTags, for PX4 external vision.

The core library is pure (no sessions, devices or files opened at import); services in
``services/`` adapt it to Zenoh, MAVLink and Rerun.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
