"""The bus over real Zenoh sessions in separate processes, through a real router."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Procs
from samples import sample_messages

from tagvio import keys, wire
from tagvio.bus import Bus, BusProfile, KeyFilter
from tagvio.errors import ConfigError

PEER = str(Path(__file__).resolve().parent / "bus_peer.py")


@pytest.mark.slow
def test_two_processes_exchange_1000_detections_and_garbage_is_counted(procs: Procs) -> None:
    """1. a subscriber process; 2. a publisher of 1000 Detections; 3. a garbage publisher (40 bad).

    Result: all 1000 received in order, exactly 40 counted as bad input, nobody crashed.
    """
    sub = procs.start(PEER, "sub", "1000", env={"PYTHONPATH": str(Path(PEER).parent.parent)})
    assert sub.stdout is not None
    assert sub.stdout.readline().strip() == b"ready"
    pub = procs.start(PEER, "pub", "1000", env={"PYTHONPATH": str(Path(PEER).parent.parent)})
    junk = procs.start(PEER, "garbage", "40", env={"PYTHONPATH": str(Path(PEER).parent.parent)})
    out, err = sub.communicate(timeout=90)
    assert sub.returncode == 0, err.decode()[-2000:]
    result = json.loads(out.decode().strip().splitlines()[-1])
    assert result["received"] == 1000 and result["unique"] == 1000 and result["in_order"]
    assert result["bad_input"] == 40
    assert result["bad_msgpack"] == 20 and result["bad_invalid"] == 20
    assert pub.wait(timeout=30) == 0 and junk.wait(timeout=30) == 0


@pytest.mark.slow
def test_latest_subscriber_never_backlogs_and_counts_drops(zenoh_router: str) -> None:
    with Bus("a", vehicle="t1") as a, Bus("b", vehicle="t1") as b:
        sub = b.subscribe_latest(keys.truth("t1"), expect="tagvio.Truth/1")
        pub = a.publisher(keys.truth("t1"))
        time.sleep(0.8)
        msg = sample_messages()["tagvio.Truth/1"]
        msg["seq"] = pub.next_seq()
        pub.put(msg)
        assert sub.recv(timeout=2.0)["seq"] == 1
        for _ in range(49):
            msg["seq"] = pub.next_seq()
            pub.put(msg)
        time.sleep(0.5)
        got = sub.recv(timeout=2.0)
        assert got is not None and got["seq"] == 50  # only the newest survives
        assert sub.recv(timeout=0.2) is None  # nothing queued behind it
        assert sub.dropped == 48 and b.stats.counter("dropped") == 48


@pytest.mark.slow
def test_latched_queryable_and_health(zenoh_router: str) -> None:
    info = sample_messages()["tagvio.CameraInfo/1"]
    with Bus("cam", vehicle="t2") as cam, Bus("user", vehicle="t2") as user:
        cam.serve(keys.camera_info("t2"), lambda: wire.encode(info))
        cam.stats.count("bad_input", 3)
        healths: list[dict] = []
        ev = threading.Event()

        def on_health(m: dict, _k: str) -> None:
            healths.append(m)
            ev.set()

        user.subscribe(keys.health("t2"), on_health, expect="tagvio.Health/1")
        time.sleep(0.5)
        cam.start_health()
        got = user.get(keys.camera_info("t2"), expect="tagvio.CameraInfo/1", timeout=3.0)
        assert got is not None and got["K"] == info["K"]
        assert ev.wait(5.0)
        assert healths[0]["service"] == "cam" and healths[0]["counters"]["bad_input"] == 3


def test_callback_exception_is_counted_not_fatal(zenoh_router: str) -> None:
    with Bus("x", vehicle="t3") as bus:
        calls: list[int] = []

        def cb(m: dict, _k: str) -> None:
            calls.append(m["seq"])
            raise RuntimeError("boom")

        bus.subscribe(keys.setpoint("t3"), cb)
        pub = bus.publisher(keys.setpoint("t3"))
        time.sleep(0.3)
        msg = sample_messages()["tagvio.Setpoint/1"]
        for i in (1, 2):
            msg["seq"] = i
            pub.put(msg)
        deadline = time.monotonic() + 3
        while len(calls) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert calls == [1, 2] and bus.stats.counter("callback_error") == 2


def test_profile_from_env_and_errors() -> None:
    p = BusProfile.from_env(
        {"TAGVIO_ZENOH_MODE": "client", "TAGVIO_ZENOH_CONNECT": "tcp/10.0.0.1:7447,tcp/x:1"}
    )
    assert p.mode == "client" and p.connect == ("tcp/10.0.0.1:7447", "tcp/x:1")
    with pytest.raises(ConfigError, match="expected peer, client or router"):
        BusProfile.from_env({"TAGVIO_ZENOH_MODE": "mesh"})
    with pytest.raises(ConfigError, match="invalid Zenoh config"):
        BusProfile(config_file="/nonexistent.json5").to_config()


def test_shared_session_direct_hand_over_and_remote_copy(zenoh_router: str) -> None:
    """Steps: two Buses on one session with a LocalHub (a direct group) and one Bus of its own
    (outside); the first publishes Detections, a bad one, then a Frame on a key nobody reads.
    Result: the sibling gets the very dict, once (no second copy through Zenoh); the outside
    Bus gets an equal decoded copy; the invalid one raises at the publisher and reaches no
    one; each Bus keeps its own counters; closing the Buses leaves the shared session open."""
    import zenoh

    from tagvio.bus import LocalHub

    session = zenoh.open(BusProfile.from_env().to_config())
    hub = LocalHub()
    msg = sample_messages()["tagvio.Detections/1"]
    mine: list[dict] = []
    outside: list[dict] = []
    try:
        with (
            Bus("detector", session=session, hub=hub) as a,
            Bus("estimator", session=session, hub=hub) as b,
            Bus("viewer") as c,
        ):
            b.subscribe(keys.detections(), lambda m, _k: mine.append(m), expect="tagvio.Detections/1")
            c.subscribe(keys.detections(), lambda m, _k: outside.append(m), expect="tagvio.Detections/1")
            pub = a.publisher(keys.detections())
            deadline = time.monotonic() + 5.0
            while not pub._remote and time.monotonic() < deadline:  # the matching listener saw c
                time.sleep(0.02)
            pub.put(msg)
            with pytest.raises(Exception, match="tags"):
                pub.put({**msg, "tags": "none"})
            a.publisher(keys.image()).put(sample_messages()["tagvio.Frame/1"])
            deadline = time.monotonic() + 5.0
            while not outside and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.2)
            assert len(mine) == 1 and mine[0] is msg
            assert outside == [msg]
            assert (
                b.stats.counter("bad_input") == 0
                and c.stats.snapshot()["rates_hz"].get("in:detections", 0) > 0
            )
            assert "in:detections" not in a.stats.snapshot()["rates_hz"]
        assert not session.is_closed()
    finally:
        session.close()


def test_heavy_frames_travel_in_shared_memory_checked_or_not(zenoh_router: str) -> None:
    """Steps: a heavy publisher puts a 720x480 Frame unchecked (encoded straight into its
    shared-memory buffer, wire.encode_parts) and checked (encoded, then copied in), and a
    small Frame; another session subscribes. Result: each sample's bytes are what
    wire.encode writes for it; the two big ones arrive as shared memory, the small one not."""
    from services.camera.core import FrameEncoder
    from tagvio.bus import SHM_MIN_BYTES, shm_provider

    if shm_provider() is None:
        pytest.skip("no POSIX shared memory here: frames are copied")
    rng = np.random.default_rng(3)
    enc = FrameEncoder("down")
    big = enc.encode(rng.integers(0, 256, (480, 720), dtype=np.uint8), stamp_ns=1, seq=1, source="cam")
    small = enc.encode(rng.integers(0, 256, (8, 8), dtype=np.uint8), stamp_ns=2, seq=2, source="cam")
    got: list[tuple[bytes, bool]] = []
    with Bus("camera") as a, Bus("detector") as b:
        b.declare_subscriber(
            keys.image(), lambda smp: got.append((smp.payload.to_bytes(), smp.payload.as_shm() is not None))
        )
        pub = a.publisher(keys.image(), heavy=True)
        deadline = time.monotonic() + 5.0
        while not pub._pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.put(big, check=False)
        pub.put({**big, "seq": 3}, check=True)
        pub.put(small, check=False)
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert len(wire.encode(big)) >= SHM_MIN_BYTES > len(wire.encode(small))
    assert got == [
        (wire.encode(big), True),
        (wire.encode({**big, "seq": 3}), True),
        (wire.encode(small), False),
    ]


# --- key filters: Zenoh's own matching -------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("tagvio/uav0/vo/main", False),  # excluded by tagvio/*/vo/**
        ("tagvio/uav0/vo", False),  # ** matches no chunk too
        ("tagvio/uav0/detections", True),
        ("tagvio/uav0/camera/down/image", False),  # excluded by **/image
        ("tagvio/uav0/camera/down/info", True),
        ("tagvio/uav1/sim/truth", True),
        ("tagvio/a/b/vo/main", True),  # * is exactly one chunk: tagvio/*/vo/** does not reach it
        ("tagvio", True),  # tagvio/** includes tagvio itself
        ("other/uav0/detections", False),  # not included
        ("tagvio//x", False),  # not a key: matches nothing
    ],
)
def test_key_filter_wildcards(key: str, expected: bool) -> None:
    """* = one chunk, ** = any number of chunks (none too), include then exclude."""
    flt = KeyFilter(("tagvio/**",), ("tagvio/*/vo/**", "**/image"))
    assert flt(key) is expected
    assert flt(key) is expected  # memoised verdict is the same


def test_key_filter_canonicalises_and_names_a_bad_expression() -> None:
    assert KeyFilter(("tagvio/**/**",))("tagvio/uav0/x")  # autocanonised to tagvio/**
    with pytest.raises(ConfigError, match="'tagvio/ima\\*' is not a Zenoh key expression"):
        KeyFilter(("tagvio/ima*",))
    with pytest.raises(ConfigError, match="is not a Zenoh key expression"):
        KeyFilter(exclude=("/leading",))


def test_recorder_config_refuses_a_bad_key_expression() -> None:
    from services.recorder.config import Config
    from tagvio.config import load_config

    with pytest.raises(ConfigError, match="'a//b' is not a Zenoh key expression: .*empty chunks"):
        load_config(Config, None, overrides={"exclude": ["a//b"]}, env_prefix="TAGVIO_RECORDER_")


@pytest.mark.parametrize("expr", ["tagvio/*/vo/**", "**/image", "tagvio/uav0/*", "tagvio/**/info"])
def test_key_filter_agrees_with_a_zenoh_subscriber(expr: str) -> None:
    """1. a real in-process Zenoh peer subscribes to ``expr``; 2. puts on twelve keys.

    Result: the keys the subscriber receives are exactly those KeyFilter((expr,)) passes.
    """
    import zenoh

    published = [
        "tagvio/uav0/vo/main", "tagvio/uav0/vo", "tagvio/uav0/vo/a/b", "tagvio/uav1/vo/iqr",
        "tagvio/uav0/camera/down/image", "tagvio/uav0/camera/down/info", "tagvio/uav0/detections",
        "tagvio/uav0", "tagvio/a/b/vo/main", "other/image", "image", "tagvio/uav0/sim/truth",
    ]  # fmt: skip
    got: set[str] = set()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.add(str(sample.key_expr))

    conf = zenoh.Config.from_json5('{mode: "peer", scouting: {multicast: {enabled: false}}}')
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(expr, on_sample)
        for key in published:
            session.put(key, b"x")
        deadline = time.monotonic() + 2.0
        flt = KeyFilter((expr,))
        want = {k for k in published if flt(k)}
        while time.monotonic() < deadline and got != want:
            time.sleep(0.02)
        sub.undeclare()
    assert want and got == want
