"""The detector service: AprilTag 3 detection with both IPPE poses per tag (see README.md)."""
