"""The MAVLink transport of the service: a pymavlink connection used as a byte pipe.

``parse_connection`` turns a connection string into pymavlink's (device, baud) and says
whether reads are datagrams (UDP: one packet per read, a cut packet is discarded) or a byte
stream (serial, TCP). ``MavLink`` opens it, reads with a timeout, writes bytes, and can be
reopened after a failure. Parsing and packing stay in the core.
"""

from __future__ import annotations

import logging
import select
from dataclasses import dataclass
from typing import Any

from tagvio.errors import ConfigError

log = logging.getLogger("tagvio.px4bridge")

_UDP = ("udpin:", "udpout:", "udp:", "udpbcast:")


@dataclass(frozen=True)
class Endpoint:
    """What pymavlink.mavutil.mavlink_connection needs, plus the read semantics."""

    device: str
    baud: int
    datagram: bool
    kind: str


def parse_connection(url: str, baud: int = 921600) -> Endpoint:
    """``udpin:H:P`` | ``udpout:H:P`` | ``tcp:H:P`` | ``serial:/dev/X[:BAUD]`` | ``/dev/X[,BAUD]``.

    Raises:
        ConfigError: an empty or unknown string.
    """
    u = url.strip()
    if u.startswith(_UDP):
        host_port = u.split(":", 1)[1]
        if ":" not in host_port:
            raise ConfigError(f"connection {url!r}: expected {u.split(':', 1)[0]}:HOST:PORT")
        return Endpoint(u, baud, True, "udp")
    if u.startswith(("tcp:", "tcpin:")):
        return Endpoint(u, baud, False, "tcp")
    if u.startswith("serial:"):
        u = u[len("serial:") :]
        dev, sep, rate = u.rpartition(":")
        if sep and rate.isdigit():
            return Endpoint(dev, int(rate), False, "serial")
        return Endpoint(u, baud, False, "serial")
    if u.startswith(("/dev/", "COM")):
        dev, sep, rate = u.partition(",")
        if sep and not rate.isdigit():
            raise ConfigError(f"connection {url!r}: baud {rate!r} is not a number")
        return Endpoint(dev, int(rate) if sep else baud, False, "serial")
    raise ConfigError(
        f"connection {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "serial:/dev/ttyACM0:921600 or /dev/ttyACM0,921600"
    )


class MavLink:
    """A reopenable pymavlink connection carrying raw MAVLink bytes. Use as a context manager."""

    def __init__(self, endpoint: Endpoint, *, source_system: int, source_component: int) -> None:
        self.endpoint = endpoint
        self._src = (source_system, source_component)
        self._conn: Any = None

    @property
    def datagram(self) -> bool:
        """True when one read is one datagram (UDP)."""
        return self.endpoint.datagram

    @property
    def is_open(self) -> bool:
        """True while a connection is open."""
        return self._conn is not None

    def open(self) -> None:
        """Open the connection (pymavlink); raises OSError or ConfigError on failure."""
        from pymavlink import mavutil  # the transport only; packets are built by the core

        try:
            self._conn = mavutil.mavlink_connection(
                self.endpoint.device,
                baud=self.endpoint.baud,
                source_system=self._src[0],
                source_component=self._src[1],
                autoreconnect=False,
            )
        except ModuleNotFoundError as err:  # pyserial is needed for serial ports only
            raise ConfigError(
                f"{self.endpoint.device}: {err} (pip install pyserial for serial links)"
            ) from err
        log.info("px4bridge: MAVLink on %s (%s)", self.endpoint.device, self.endpoint.kind)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError as err:
                log.debug("close failed: %s", err)
            self._conn = None

    def reopen(self) -> None:
        """Close and open again (link lost, I/O error)."""
        self.close()
        self.open()

    def recv(self, timeout: float) -> bytes:
        """Bytes read within ``timeout`` s (b'' when none)."""
        if self._conn is None:
            return b""
        fd = getattr(self._conn, "fd", None)
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return b""
        data = self._conn.recv(4096) if self.endpoint.kind != "udp" else self._conn.recv()
        return bytes(data or b"")

    def write(self, data: bytes) -> None:
        """Send one packet; raises OSError on a dead link."""
        if self._conn is not None:
            self._conn.write(data)

    def __enter__(self) -> MavLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
