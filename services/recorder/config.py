"""Configuration of the recorder service."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Config:
    """Recorder settings (``--config FILE``, ``TAGVIO_RECORDER_<FIELD>``, ``--set k=v``).

    Attributes:
        out: the MCAP file to write.
        include: key expressions to record (default: every key of every vehicle).
        exclude: key expressions not to record (e.g. ``**/image`` to skip the frames).
        chunk_size: MCAP chunk size, bytes (small: a crash loses at most one chunk).
        flush_s: flush the open chunk and the file at least this often, s.
        compression: chunk compression.
        max_queue: messages buffered between the Zenoh thread and the writer; beyond it new
            messages are dropped and counted (``dropped``), so memory stays bounded.
        duration_s: stop after this long (0 = until SIGINT/SIGTERM).
    """

    out: str = "recording.mcap"
    include: tuple[str, ...] = ("tagvio/**",)
    exclude: tuple[str, ...] = ()
    chunk_size: int = 256 * 1024
    flush_s: float = 0.5
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    max_queue: int = 2000
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        if self.chunk_size < 1024 or self.max_queue < 1 or self.flush_s <= 0:
            raise ValueError("chunk_size >= 1024, max_queue >= 1 and flush_s > 0 are required")
        from tagvio.bus import KeyFilter  # Zenoh's matching: imported only where it is needed

        KeyFilter(self.include, self.exclude)  # raises ConfigError naming a bad key expression
