"""One exit-code rule for every service (tagvio/service.py), and the group runner's checks."""

from __future__ import annotations

import importlib
import threading
from pathlib import Path

import pytest

from apps.group import main as group_main
from apps.group import split_members
from tagvio.service import EXIT_CONFIG, ServiceDef, prepare

SERVICES = ("camera", "detector", "estimator", "px4bridge", "sim", "offboard", "recorder", "viz")


@pytest.mark.parametrize("name", SERVICES)
def test_every_service_is_a_servicedef_and_exits_2_on_a_bad_config(name: str) -> None:
    """Steps: ``main(["--set", "no_such_key=1"])`` of each service, in this process.
    Result: exit code 2 (a bad config: it never started, no session opened) for all eight."""
    module = importlib.import_module(f"services.{name}.service")
    assert isinstance(module.SERVICE, ServiceDef) and module.SERVICE.service == name
    assert module.main(["--set", "no_such_key=1"]) == EXIT_CONFIG


def test_a_bad_value_is_exit_2_too_and_argparse_usage_errors_stay_2(tmp_path: Path) -> None:
    """Result: a value a config rejects (px4bridge's connection, the camera's rate) is 2; an
    unknown option is argparse's SystemExit(2)."""
    from services.camera.service import main as camera
    from services.px4bridge.service import main as bridge

    assert bridge(["--connection", "bluetooth:xx"]) == EXIT_CONFIG
    assert camera(["--source", "images", "--path", str(tmp_path), "--set", "rate_hz=-1"]) == EXIT_CONFIG
    with pytest.raises(SystemExit) as exc:
        bridge(["--no-such-option"])
    assert exc.value.code == 2


def test_prepare_gives_the_health_name_and_vehicle() -> None:
    """Result: the estimator's instance defaults to estimator-<name>; --vehicle is kept."""
    from services.estimator.service import SERVICE

    map_path = str(Path(__file__).resolve().parents[2] / "configs" / "maps" / "seed-737.yaml")
    p = prepare(SERVICE, ["--map", map_path, "--name", "thesis", "--vehicle", "uav4"])
    assert (p.name, p.vehicle) == ("estimator-thesis", "uav4")


def test_group_arguments_and_refusals() -> None:
    """Result: members split on '--'; no member, an unknown service, two members with one
    Health name, or the recorder (raw Zenoh samples) in a direct group exit 2 before any session."""
    assert split_members(["--delivery", "zenoh", "--", "camera", "--source", "sim", "--", "offboard"]) == (
        ["--delivery", "zenoh"],
        [["camera", "--source", "sim"], ["offboard"]],
    )
    assert group_main([]) == EXIT_CONFIG
    assert group_main(["--", "teleporter"]) == EXIT_CONFIG
    assert group_main(["--", "offboard", "--", "offboard"]) == EXIT_CONFIG
    assert group_main(["--", "recorder", "--out", "x.mcap"]) == EXIT_CONFIG


def test_service_main_runs_until_stop_and_closes(zenoh_router: str) -> None:
    """Steps: the offboard service through service_main with a stop event set after 0.5 s.
    Result: exit 0 once stopped (the service loop and its Bus closed)."""
    from services.offboard.service import SERVICE
    from tagvio.service import service_main

    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    traj = str(Path(__file__).resolve().parents[2] / "configs" / "trajectories" / "square.yaml")
    assert service_main(SERVICE, ["--trajectory", traj], stop=stop) == 0


def test_a_service_process_freezes_its_start_up_heap(zenoh_router: str, tmp_path: Path) -> None:
    """Steps: ``tagvio run offboard`` as a process (TAGVIO_LOG=DEBUG), SIGTERM once it logs.

    Result: before its loop it froze its start-up objects out of the collector (tens of
    thousands: settle_heap; full collections of that heap cost 26-37 ms with the GIL held)
    and raised the young generation's threshold above a frame's messages, and it exits 0.
    In-process callers (the test above) keep their collector: the freeze is for a process
    that is the service.
    """
    import os
    import re
    import signal
    import subprocess
    import sys
    import time

    from tagvio.service import YOUNG_GC_THRESHOLD

    traj = str(Path(__file__).resolve().parents[2] / "configs" / "trajectories" / "square.yaml")
    env = {
        **os.environ,
        "TAGVIO_LOG": "DEBUG",
        "TAGVIO_ZENOH_CONNECT": zenoh_router,
        "TAGVIO_ZENOH_MODE": "client",
    }
    log = tmp_path / "offboard.log"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "apps.cli", "run", "offboard", "--trajectory", traj], stderr=err, env=env
        )
        try:
            deadline = time.monotonic() + 120.0
            while "start-up heap settled" not in log.read_text() and time.monotonic() < deadline:
                assert proc.poll() is None, log.read_text()[-2000:]
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=60) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
    m = re.search(r"start-up heap settled: (\d+) objects frozen .* young threshold (\d+)", log.read_text())
    assert m is not None and int(m.group(1)) > 10_000
    assert int(m.group(2)) == YOUNG_GC_THRESHOLD
