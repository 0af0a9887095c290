"""PX4's Zenoh set-up for px4bridge's ``zenoh`` transport: the files and parameters PX4 needs.

PX4 v1.17's Zenoh module (ZENOH_ENABLE 1, then reboot) reads three files from ``zenoh/`` in its
root (the SITL working directory; the SD card on a flight controller):

- ``net.txt``: ``client;<router locator>``, the Zenoh router tagvio runs;
- ``sub.csv``: ``/fmu/in/<topic>;<uORB topic>;<instance>`` per topic PX4 subscribes. PX4's
  default maps /fmu/in/vehicle_visual_odometry to the uORB topic ``vehicle_odometry``, which
  EKF2 does not read: our line says ``vehicle_visual_odometry``;
- ``pub.csv``: the same for what PX4 publishes; ours lists only what the bridge reads (PX4's
  default streams vehicle_attitude and sensor_combined at 250 Hz besides) plus the two echoes
  the bridge times PX4's clock with (onboard_computer_status, vehicle_visual_odometry).

PX4 writes its defaults only when a file is missing, so writing ours first is the whole set-up.
``EKF2_EV_QMIN 0`` goes with PX4 v1.17.0: its subscriber cuts the VehicleOdometry's quality
byte (tagvio/px4msgs.py), so a quality gate would reject every pose.
"""

from __future__ import annotations

from pathlib import Path

from services.px4bridge.zenohcore import PX4_PUBLISHES, PX4_SUBSCRIBES
from tagvio.px4params import Param

ZENOH_PARAMS = (Param("ZENOH_ENABLE", 1, 6),)
V117_PARAMS = (Param("EKF2_EV_QMIN", 0, 6),)
"""With PX4 v1.17.0 (payload guard): EV quality arrives as a byte read past the payload."""


def zenoh_files(router: str) -> dict[str, str]:
    """net.txt, sub.csv and pub.csv for a PX4 that joins ``router`` (e.g. ``tcp/127.0.0.1:7447``)."""
    if "/" not in router:
        raise ValueError(f"router {router!r}: expected a Zenoh locator like tcp/HOST:PORT")
    return {
        "net.txt": f"client;{router}\n",
        "sub.csv": "".join(f"/fmu/in/{t};{t};0\n" for t in PX4_SUBSCRIBES),
        "pub.csv": "".join(f"/fmu/out/{t};{t};0\n" for t in PX4_PUBLISHES),
    }


def write_zenoh_config(root: str | Path, router: str) -> list[Path]:
    """Write ``root/zenoh/{net.txt,sub.csv,pub.csv}``; the paths written."""
    d = Path(root) / "zenoh"
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in zenoh_files(router).items():
        (d / name).write_text(text)
        out.append(d / name)
    return out
