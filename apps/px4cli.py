"""``tagvio px4 params FILE --connection URL``: apply a QGC .params file to PX4 over MAVLink.

``tagvio px4 zenoh ROOT [--router tcp/HOST:PORT] [--connection URL]``: PX4's Zenoh set-up for
px4bridge's ``zenoh`` transport (apps/px4zenoh.py: zenoh/net.txt, sub.csv with the
vehicle_visual_odometry line fixed, pub.csv; ZENOH_ENABLE 1 and EKF2_EV_QMIN 0).

For each parameter of FILE (configs/px4/*.params): read the autopilot's value
(PARAM_REQUEST_READ), send PARAM_SET where it differs (PX4's bytewise INT32 encoding), wait for
the PARAM_VALUE echo (resent up to ``--retries`` times), then read every parameter back and
print a diff: name, before, wanted, after, status (``ok``, ``set``, ``MISMATCH``, ``missing``).
Exit 0 when every read-back equals the file, 1 otherwise. PX4 saves a PARAM_SET at once; EKF2
reads most of its parameters at boot, so reboot the autopilot afterwards (``--reboot`` sends
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN). ``--dry-run`` only reads and prints the diff.

Connect as a ground station: PX4 SITL's GCS link is ``udpin:127.0.0.1:14550``; a serial
TELEM port ``serial:/dev/ttyUSB0:57600``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

from tagvio.errors import TagvioError
from tagvio.px4params import Param, from_wire, load_params, param_name, same_value, to_wire


class Px4LinkError(TagvioError):
    """No autopilot answered on the connection."""


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options."""
    ap = argparse.ArgumentParser(prog="tagvio px4", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("params", help="PARAM_SET a .params file with read-back and a diff")
    p.add_argument("file", help="QGC .params file (configs/px4/*.params)")
    p.add_argument("--connection", default="udpin:127.0.0.1:14550", help="pymavlink connection string")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the autopilot")
    p.add_argument("--retries", type=int, default=3, help="PARAM_SET/READ attempts per parameter")
    p.add_argument("--dry-run", action="store_true", help="read and diff only, set nothing")
    p.add_argument("--reboot", action="store_true", help="reboot the autopilot after setting")
    z = sub.add_parser("zenoh", help="set PX4 up for px4bridge's zenoh transport (apps/px4zenoh.py)")
    z.add_argument(
        "root", help="PX4's root: the SITL working dir, or the SD card's root on a flight controller"
    )
    z.add_argument("--router", default="tcp/127.0.0.1:7447", help="the Zenoh router PX4 joins")
    z.add_argument("--connection", help="also PARAM_SET ZENOH_ENABLE 1 and EKF2_EV_QMIN 0 over MAVLink")
    z.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the autopilot")
    return ap.parse_args(list(argv))


def zenoh_setup(a: argparse.Namespace) -> int:
    """``tagvio px4 zenoh``: write PX4's zenoh/ files; with --connection set its parameters too."""
    from apps.px4zenoh import V117_PARAMS, ZENOH_PARAMS, write_zenoh_config

    for path in write_zenoh_config(a.root, a.router):
        print(f"wrote {path}")
    params = [*ZENOH_PARAMS, *V117_PARAMS]
    if not a.connection:
        print("set on PX4, then reboot: " + ", ".join(f"{p.name} {p.text()}" for p in params))
        return 0
    link = ParamLink(a.connection, a.timeout)
    try:
        rows = apply_params(link, params, retries=3, dry_run=False)
    finally:
        link.close()
    print(table(rows))
    print("reboot PX4: its Zenoh module starts at boot")
    return 1 if any(r["status"] in ("MISMATCH", "missing") for r in rows) else 0


class ParamLink:
    """A ground-station MAVLink link to one autopilot, for the parameter protocol."""

    def __init__(self, connection: str, timeout: float) -> None:
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(connection, source_system=255, source_component=190)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hb = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                self.target = (hb.get_srcSystem(), hb.get_srcComponent())
                return
        self.conn.close()
        raise Px4LinkError(f"no autopilot HEARTBEAT on {connection} within {timeout} s")

    def close(self) -> None:
        """Close the connection."""
        self.conn.close()

    def _await_value(self, name: str, timeout: float) -> tuple[float, int] | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(
                type="PARAM_VALUE", blocking=True, timeout=max(0.01, deadline - time.monotonic())
            )
            if m is not None and param_name(m.param_id) == name:
                return float(m.param_value), int(m.param_type)
        return None

    def read(self, name: str, retries: int) -> float | None:
        """The autopilot's value of ``name`` (None if it has no such parameter)."""
        for _ in range(retries):
            self.conn.mav.param_request_read_send(*self.target, name.encode(), -1)
            got = self._await_value(name, 1.0)
            if got is not None:
                return from_wire(*got)
        return None

    def set(self, p: Param, retries: int) -> float | None:
        """PARAM_SET ``p``; the echoed value (None without an echo)."""
        for _ in range(retries):
            self.conn.mav.param_set_send(*self.target, p.name.encode(), to_wire(p), p.type)
            got = self._await_value(p.name, 1.0)
            if got is not None:
                return from_wire(*got)
        return None

    def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN(1): reboot the autopilot."""
        cmd = self.mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        self.conn.mav.command_long_send(*self.target, cmd, 0, 1, 0, 0, 0, 0, 0, 0)


def _shown(p: Param, v: float | None) -> str:
    if v is None:
        return "missing"
    return str(int(v)) if p.is_int else f"{v:g}"


def apply_params(link: Any, params: list[Param], *, retries: int, dry_run: bool) -> list[dict[str, str]]:
    """Read, set what differs, read back; one row per parameter (name, before, wanted, after, status)."""
    rows = []
    for p in params:
        before = link.read(p.name, retries)
        if before is not None and not dry_run and not same_value(p, before):
            link.set(p, retries)
        after = link.read(p.name, retries) if not dry_run else before
        if after is None:
            status = "missing"
        elif same_value(p, after):
            status = "ok" if before is not None and same_value(p, before) else "set"
        else:
            status = "MISMATCH"
        rows.append(
            {
                "name": p.name,
                "before": _shown(p, before),
                "wanted": _shown(p, p.value),
                "after": _shown(p, after),
                "status": status,
            }
        )
    return rows


def table(rows: list[dict[str, str]]) -> str:
    """The diff as an aligned text table."""
    cols = ("name", "before", "wanted", "after", "status")
    w = {c: max(len(c), *(len(r[c]) for r in rows)) for c in cols}
    lines = ["  ".join(c.ljust(w[c]) for c in cols)]
    lines += ["  ".join(r[c].ljust(w[c]) for c in cols) for r in rows]
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    """Entry point of ``tagvio px4``."""
    a = parse_args(argv)
    if a.cmd == "zenoh":
        return zenoh_setup(a)
    params = load_params(a.file)
    link = ParamLink(a.connection, a.timeout)
    try:
        rows = apply_params(link, params, retries=a.retries, dry_run=a.dry_run)
        print(table(rows))
        bad = [r for r in rows if r["status"] in ("MISMATCH", "missing")]
        changed = sum(r["status"] == "set" for r in rows)
        print(f"{len(rows)} parameters: {changed} set, {len(bad)} not as in {a.file}")
        if a.reboot and not a.dry_run and changed:
            link.reboot()
            print("reboot requested (EKF2 reads most parameters at boot)")
        elif changed:
            print("reboot the autopilot: EKF2 reads most of these parameters at boot")
    finally:
        link.close()
    return 1 if bad else 0
