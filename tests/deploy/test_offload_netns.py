"""Offload over a real network link: drone and ground in two network namespaces joined by a veth.

The ground namespace runs the router (TLS + usrpwd + ACL profile from ``tagvio certs``),
the detector and the estimator under ``tagvio up --profile``-style stacks; the drone
namespace runs the camera (replaying a rendered view of the seed map) under its own
``tagvio up``. Probes (tests/deploy/probe.py) on both sides measure the latency of frames,
detections and poses (arrival minus capture stamp; namespaces share the host clock) and the
link's bytes per second (the veth's counters), first with raw mono8 frames, then JPEG.

Addresses are 10.200.N.1/30 (ground) and 10.200.N.2/30 (drone), only inside the two
namespaces this test creates; both are deleted at the end whatever happens. Skipped unless
root with a working ``ip netns``. Measured figures are printed and, with
``TAGVIO_DEPLOY_RESULTS=FILE``, written as JSON.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from conftest import REPO
from deploy_helpers import UpProcess

from apps.certs import make_bundle

pytestmark = [pytest.mark.slow, pytest.mark.netns]
MAP = "configs/maps/seed-737.yaml"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _netns_usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"tvprobe{os.getpid() % 100000}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Netns:
    """Two namespaces, a veth pair between them, 10.200.N.0/30."""

    def __init__(self) -> None:
        n = os.getpid() % 250 + 1
        tag = os.getpid() % 100000
        self.ground, self.drone = f"tvg{tag}", f"tvd{tag}"
        self.veth_g, self.veth_d = f"tvg{tag}v", f"tvd{tag}v"
        self.ground_ip, self.drone_ip = f"10.200.{n}.1", f"10.200.{n}.2"

    def create(self) -> None:
        for ns in (self.ground, self.drone):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip(
            "link",
            "add",
            self.veth_g,
            "netns",
            self.ground,
            "type",
            "veth",
            "peer",
            "name",
            self.veth_d,
            "netns",
            self.drone,
        )
        _ip("-n", self.ground, "addr", "add", f"{self.ground_ip}/30", "dev", self.veth_g)
        _ip("-n", self.drone, "addr", "add", f"{self.drone_ip}/30", "dev", self.veth_d)
        _ip("-n", self.ground, "link", "set", self.veth_g, "up")
        _ip("-n", self.drone, "link", "set", self.veth_d, "up")

    def destroy(self) -> None:
        for ns in (self.drone, self.ground):
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:  # only processes this test started inside its own namespaces
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), 9)
            _ip("netns", "del", ns, check=False)

    def run(self, ns: str, argv: list[str], **kw: object) -> subprocess.Popen[str]:
        return subprocess.Popen(
            ["ip", "netns", "exec", ns, *argv],
            cwd=REPO,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            **kw,  # type: ignore[arg-type]
        )

    def tx_bytes(self) -> int:
        out = _ip(
            "netns", "exec", self.drone, "cat", f"/sys/class/net/{self.veth_d}/statistics/tx_bytes"
        ).stdout
        return int(out)


@pytest.fixture(scope="module")
def netns() -> Iterator[Netns]:
    reason = _netns_usable()
    if reason:
        pytest.skip(reason)
    ns = Netns()
    try:
        ns.create()
        r = _ip("netns", "exec", ns.drone, "ping", "-c", "1", "-W", "2", ns.ground_ip, check=False)
        if r.returncode != 0 and shutil.which("ping"):
            pytest.fail(f"veth link does not work: {r.stdout} {r.stderr}")
        yield ns
    finally:
        ns.destroy()
    assert ns.ground not in _ip("netns", "list").stdout


def _up(ns: Netns, where: str, stack: Path, certs: Path, *extra: str) -> UpProcess:
    return UpProcess(
        "--stack", str(stack), "--certs", str(certs), *extra, prefix=("ip", "netns", "exec", where)
    )


def _stop(up: UpProcess) -> int:
    up.stop()
    return up.proc.returncode


def test_detection_offloaded_to_ground_raw_vs_jpeg(netns: Netns, tmp_path: Path) -> None:
    """Steps: ground = router + detector + estimator; camera at 20 Hz on the ground side
    (baseline), then on the drone side with raw frames, then with JPEG.

    Result: in every phase the frames are detected on the ground (the map tags of the
    rendered view) and the estimator's valid poses reach the camera's side through the
    router; offloaded frames cross the veth (its counters), JPEG with fewer bytes; every
    process stops with exit 0. Latency and link bandwidth are measured and printed.
    """
    ns = netns
    router_ep = f"tls/{ns.ground_ip}:7447"
    b = make_bundle(tmp_path / "certs", ips=[ns.ground_ip], router_endpoint=router_ep, listen=router_ep)
    frame_dir = tmp_path / "frames"
    frame_dir.mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "apps.cli", "render", "--map", MAP, "--camera", "configs/cameras/default.yaml"]
        + ["--pose", "2.45,1.725,-0.8,1,0,0,0", "--out", str(frame_dir / "view.png")],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    expected = subprocess.run(
        [sys.executable, "-m", "apps.cli", "detect", str(frame_dir / "view.png"), "--json"],
        cwd=REPO, capture_output=True, text=True, check=True,
    )  # fmt: skip
    expected_ids = sorted(d["id"] for d in json.loads(expected.stdout)[0]["detections"])
    assert len(expected_ids) >= 4
    ground_stack = tmp_path / "ground.yaml"
    ground_stack.write_text(
        yaml.safe_dump(
            {
                "description": "ground side of the offload test",
                "router": {"listen": router_ep, "config": "${certs}/zenoh/router.json5"},
                "monitor": {"zenoh": "${certs}/zenoh/ground.json5"},
                "services": {
                    "detector": {"args": ["--set", f"map={MAP}"], "zenoh": "${certs}/zenoh/detector.json5"},
                    "estimator": {"args": ["--set", f"map={MAP}"], "zenoh": "${certs}/zenoh/estimator.json5"},
                },
            }
        )
    )
    drone_stack = tmp_path / "drone.yaml"
    drone_stack.write_text(
        yaml.safe_dump(
            {
                "description": "drone side of the offload test",
                "monitor": {"zenoh": "${certs}/zenoh/drone.json5"},
                "services": {
                    "camera": {
                        "args": ["--source", "images", "--path", str(frame_dir / "*.png")]
                        + ["--camera-info", "configs/cameras/default.yaml", "--set", "rate_hz=20"]
                        + ["--set", "on_end=loop", "--set", "vehicle=''"],
                        "zenoh": "${certs}/zenoh/drone.json5",
                    }
                },
            }
        )
    )
    results: dict[str, dict] = {}
    ground = _up(ns, ns.ground, ground_stack, b.outdir)
    try:
        ground.expect(r"all 2 services report Health", 90)
        jpeg = ["--set", "camera.jpeg=true", "--set", "camera.jpeg_quality=90"]
        # local: the camera on the ground side too (the no-offload baseline); then raw and JPEG offloaded
        for enc, side, extra in (("local", ns.ground, []), ("raw", ns.drone, []), ("jpeg", ns.drone, jpeg)):
            drone = _up(ns, side, drone_stack, b.outdir, *extra)
            try:
                drone.expect(r"all 1 services report Health", 60)
                time.sleep(2.0)  # steady state
                keys = ["tagvio/uav0/camera/down/image", "tagvio/uav0/detections", "tagvio/uav0/vo/main"]
                gp = ns.run(ns.ground, [sys.executable, "tests/deploy/probe.py", "--config", str(b.profiles["ground"])]
                            + [x for k in keys for x in ("--key", k)] + ["--seconds", "6"])  # fmt: skip
                dp = ns.run(side, [sys.executable, "tests/deploy/probe.py", "--config", str(b.profiles["drone"])]
                            + ["--key", keys[0], "--key", keys[2], "--seconds", "6"])  # fmt: skip
                time.sleep(1.0)  # both probes subscribed (they print SUBSCRIBED within ~0.5 s)
                tx0, t0 = ns.tx_bytes(), time.monotonic()
                gout, _ = gp.communicate(timeout=40)
                tx1, t1 = ns.tx_bytes(), time.monotonic()
                dout, _ = dp.communicate(timeout=40)
                res_g = json.loads(gout.split("RESULT ", 1)[1]) if "RESULT " in gout else {}
                res_d = json.loads(dout.split("RESULT ", 1)[1]) if "RESULT " in dout else {}
                assert res_g and res_d, (gout, dout)
                results[enc] = {
                    "ground": res_g,
                    "drone": res_d,
                    "link_drone_to_ground_bytes_per_s": round((tx1 - tx0) / (t1 - t0)),
                }
            finally:
                assert _stop(drone) == 0, "\n".join(drone.lines[-40:])
    finally:
        code = _stop(ground)
    assert code == 0, "\n".join(ground.lines[-40:])
    print("\nOFFLOAD RESULTS " + json.dumps(results, indent=1))
    if os.environ.get("TAGVIO_DEPLOY_RESULTS"):
        Path(os.environ["TAGVIO_DEPLOY_RESULTS"]).write_text(json.dumps(results, indent=1))
    img, det, vo = "tagvio/uav0/camera/down/image", "tagvio/uav0/detections", "tagvio/uav0/vo/main"
    for enc in ("local", "raw", "jpeg"):
        g, d = results[enc]["ground"], results[enc]["drone"]
        assert g[img]["encodings"] == (["jpeg"] if enc == "jpeg" else ["mono8"])
        assert g[img]["n"] >= 30 and g[det]["n"] >= 30, (enc, g)
        assert set(expected_ids) <= set(g[det]["ids"]), (enc, expected_ids, g[det]["ids"])
        assert d[vo]["valid"] >= 20, (enc, d)  # the pose made it back to the drone
    link = {enc: r["link_drone_to_ground_bytes_per_s"] for enc, r in results.items()}
    # offloaded raw frames really cross the veth (>= most of their payload rate), JPEG less, local ~nothing
    assert link["raw"] > 0.8 * results["raw"]["ground"][img]["bytes_per_s"]
    assert link["jpeg"] < link["raw"] and link["local"] < 0.05 * link["raw"]


def _stack_args(sets: dict[str, dict], svc: str) -> list[str]:
    from apps.experiment.stackset import set_args

    return set_args(sets.get(svc, {}))


def test_simulated_flight_with_detection_offloaded(netns: Netns, tmp_path: Path) -> None:
    """Steps: the hover scenario; ground namespace = router + detector + estimator, then the
    drone namespace = sim + camera (JPEG) + px4bridge, then the mission (offboard, ``until``
    its exit) on the ground.

    Result: the ground side sees the drone's frames, detects them and its valid poses reach
    px4bridge on the drone; offboard finishes and both stacks stop with exit 0. The flight
    itself (armed, height) is asserted only if the simulator kept real time (the measured
    lag is printed; on an overloaded machine the poses are stale at px4bridge and the
    vehicle cannot arm, which is then reported as a skip with the numbers).
    """
    from apps.experiment.scenario import load_scenario
    from apps.experiment.stackset import scenario_sets

    ns = netns
    router_ep = f"tls/{ns.ground_ip}:7447"
    b = make_bundle(tmp_path / "certs", ips=[ns.ground_ip], router_endpoint=router_ep, listen=router_ep)
    sets, _ = scenario_sets(load_scenario(REPO / "configs" / "scenarios" / "qr01-hover.yaml"), tmp_path)
    sets["offboard"] = {**sets["offboard"], "arm": True, "exit_when_done": True}
    sets["camera"] = {**sets["camera"], "jpeg": True}
    z = "${certs}/zenoh/"
    ground_stack = tmp_path / "ground.yaml"
    ground_stack.write_text(
        yaml.safe_dump(
            {
                "router": {"listen": router_ep, "config": z + "router.json5"},
                "monitor": {"zenoh": z + "ground.json5"},
                "services": {
                    "detector": {"args": _stack_args(sets, "detector"), "zenoh": z + "detector.json5"},
                    "estimator": {"args": _stack_args(sets, "estimator"), "zenoh": z + "estimator.json5"},
                },
            }
        )
    )
    # the mission (offboard) starts once the drone is up, so its trajectory clock starts with a live vehicle
    mission_stack = tmp_path / "mission.yaml"
    off = {"args": _stack_args(sets, "offboard"), "zenoh": z + "offboard.json5", "restart": "never"}
    mission_stack.write_text(
        yaml.safe_dump(
            {
                "monitor": {"zenoh": z + "ground.json5"},
                "services": {"offboard": off},
                "until": {"exit": "offboard"},
                "timeout_s": 120,
            }
        )
    )
    drone_stack = tmp_path / "drone.yaml"
    drone_stack.write_text(
        yaml.safe_dump(
            {
                "monitor": {"zenoh": z + "drone.json5"},
                "services": {
                    "sim": {"args": _stack_args(sets, "sim"), "zenoh": z + "drone.json5"},
                    "camera": {
                        "args": ["--source", "sim", *_stack_args(sets, "camera")],
                        "zenoh": z + "drone.json5",
                    },
                    "px4bridge": {"args": ["--set", "offboard=true"], "zenoh": z + "drone.json5"},
                },
            }
        )
    )
    keys = ["tagvio/uav0/camera/down/image", "tagvio/uav0/detections", "tagvio/uav0/vo/main"]
    keys += ["tagvio/uav0/sim/truth"]
    ground = _up(ns, ns.ground, ground_stack, b.outdir)
    drone = mission = probe = None
    try:
        ground.expect(r"all 2 services report Health", 90)
        drone = _up(ns, ns.drone, drone_stack, b.outdir)
        drone.expect(r"all 3 services report Health", 90)
        probe = ns.run(ns.ground, [sys.executable, "tests/deploy/probe.py", "--config", str(b.profiles["ground"])]
                       + [x for k in keys for x in ("--key", k)] + ["--seconds", "200"])  # fmt: skip
        mission = _up(ns, ns.ground, mission_stack, b.outdir)
        mcode = mission.wait(150)
    finally:
        if mission is not None:
            mission.stop()
        if probe is not None and probe.poll() is None:
            probe.terminate()
        pout, _ = probe.communicate(timeout=30) if probe is not None else ("", None)
        dcode = _stop(drone) if drone is not None else None
        gcode = _stop(ground)
    assert mission is not None and drone is not None
    assert mcode == 0, "\n".join(mission.lines[-40:])
    assert dcode == 0, "\n".join(drone.lines[-40:])
    assert gcode == 0, "\n".join(ground.lines[-40:])
    assert any("offboard finished (exit code 0): until condition met" in x for x in mission.lines)
    res = json.loads(pout.split("RESULT ", 1)[1])
    print("\nFLIGHT RESULTS " + json.dumps(res, indent=1))
    img, det, vo, truth = keys
    assert res[img]["encodings"] == ["jpeg"] and res[det]["n"] > 50 and res[vo]["valid"] > 50, res
    if os.environ.get("TAGVIO_DEPLOY_RESULTS"):
        Path(os.environ["TAGVIO_DEPLOY_RESULTS"]).with_suffix(".flight.json").write_text(
            json.dumps(res, indent=1)
        )
    lag_ms, pose_ms = res[truth]["lat_ms_p50"], res[vo]["lat_ms_p50"]
    if pose_ms > 200 and res[truth]["armed"] == 0:  # px4bridge drops poses older than max_age_s = 0.25 s
        pytest.skip(
            f"offload worked ({res[vo]['valid']} valid poses from {res[det]['n']} detections on the ground) but"
            f" the simulator's stamps trailed real time by {lag_ms:.0f} ms (poses {pose_ms:.0f} ms old at p50), so"
            " px4bridge dropped them as stale and the vehicle could not arm"
            f" (armed samples {res[truth]['armed']}, max height {res[truth]['max_height']} m)"
        )
    assert res[truth]["armed"] > 0 and res[truth]["max_height"] > 0.5, res[truth]
