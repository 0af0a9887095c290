"""Exceptions of the tagvio core: one base class, one small subclass per concern."""

from __future__ import annotations


class TagvioError(Exception):
    """Base of every error tagvio raises on bad input; its message says what to do."""


class MapError(TagvioError):
    """A tag map file is unreadable or inconsistent (the message names the file and entry)."""


class ConfigError(TagvioError):
    """A configuration file or option is invalid (the message names the file and key)."""


class WireError(TagvioError):
    """A message failed to decode or validate; ``kind`` groups failures for counting."""

    def __init__(self, message: str, kind: str = "invalid") -> None:
        super().__init__(message)
        self.kind = kind


class CameraError(TagvioError):
    """A camera calibration file is unreadable or inconsistent."""
