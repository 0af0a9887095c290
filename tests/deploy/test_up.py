"""``tagvio up``: a real stack of processes (router + services) supervised end to end.

The stacks here use the built-in router, the real offboard service where it helps and a
toy service (tests/deploy/toy_service.py: a real Bus publishing Health) so that the
supervision itself is under test whatever other services exist yet.
"""

from __future__ import annotations

import io
import re
import signal
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
import yaml
from conftest import free_port
from deploy_helpers import REPO, TOY, UpProcess, pid_alive

from apps.up import ServiceSpec, Supervisor, build_argv, load_stack, processes, router_spec
from apps.up import Stack as UpStack
from tagvio.errors import ConfigError


def toy(name: str, *extra: str) -> dict:
    return {"command": [sys.executable, str(TOY), "--name", name, "--vehicle", "${vehicle}", *extra]}


def write_stack(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "stack.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.slow
def test_up_prefixes_logs_restarts_killed_service_and_stops_on_sigint(tmp_path: Path) -> None:
    """Steps: start router + toys a, b; kill -9 b; then SIGINT tagvio up.

    Result: lines are prefixed with the service name, Health of every service is seen, b is
    restarted after the configured backoff and reports Health again, SIGINT stops everything
    with exit code 0 and no process of the stack survives.
    """
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "tagvio_stack": 1,
            "description": "test stack",
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "defaults": {"backoff_s": 0.3, "stop_timeout_s": 5},
            "services": {"a": toy("a"), "b": toy("b")},
        },
    )
    up = UpProcess("--stack", str(stack))
    try:
        # every wait is on a condition with a generous deadline, never on the order in which
        # the router, the children and up print (a loaded machine reorders them)
        up.find(r"all 2 services report Health", timeout=90)
        up.find(r"^router\s+\| .*zenoh router listening", timeout=60)  # the router's own log, prefixed
        pid_a = int(up.find(r"^up\s+\| a started: pid (\d+)").group(1))
        pid_b = int(up.find(r"^up\s+\| b started: pid (\d+)").group(1))
        for name in "ab":  # each child's own output, prefixed with its name (in any order)
            up.find(rf"^{name}\s+\| toy {name} running on uav0$")
        children = psutil.Process(up.proc.pid).children(recursive=True)
        pids = {c.pid for c in children}
        assert {pid_a, pid_b} <= pids and len(pids) >= 3  # router, a, b
        since = len(up.lines)
        psutil.Process(pid_b).kill()  # kill -9
        m = up.find(r"b killed by SIGKILL after [\d.]+ s; restart #1 in ([\d.]+) s", since=since)
        assert float(m.group(1)) == pytest.approx(0.3)
        new_b = int(up.find(r"b restarted \(#1\): pid (\d+)", since=since).group(1))
        assert new_b != pid_b
        up.find(r"b reports Health \(ok\)", timeout=90, since=since)
        up.find(r"^b\s+\| toy b running on uav0$", since=since)  # its signal handler is in place
        pids |= {c.pid for c in psutil.Process(up.proc.pid).children(recursive=True)}
        up.proc.send_signal(signal.SIGINT)
        assert up.wait(60) == 0
        for line in (
            r"toy a got a stop signal",
            r"toy b got a stop signal",
            r"a stopped \(exit code 0\)",
            "router stopped",
        ):
            up.find(line, timeout=5)
        deadline = time.monotonic() + 30
        while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [p for p in pids if pid_alive(p)] == []
    finally:
        up.stop()


@pytest.mark.slow
def test_up_backoff_doubles_and_gives_up(tmp_path: Path) -> None:
    """Steps: a service that fails at once (exit 3), backoff 0.2 s, max 3 restarts.

    Result: restarts are scheduled after 0.2, 0.4, 0.8 s, then tagvio up gives up and exits 1.
    """
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "defaults": {"backoff_s": 0.2, "max_restarts": 3, "crash_loop_tries": 0},
            "services": {"bad": toy("bad", "--exit-after", "0", "--code", "3")},
        },
    )
    up = UpProcess("--stack", str(stack), "--no-health")
    try:
        assert up.wait(60) == 1
        delays = [
            float(x)
            for x in re.findall(
                r"bad exit code 3 after [\d.]+ s; restart #\d in ([\d.]+) s", "\n".join(up.lines)
            )
        ]
        assert delays == pytest.approx([0.2, 0.4, 0.8])
        assert any("gave up after 3 restarts" in line for line in up.lines)
    finally:
        up.stop()


@pytest.mark.slow
def test_up_stops_a_crash_loop_with_one_line(tmp_path: Path) -> None:
    """Steps: a service that fails the same way right after each start (exit 3), beside a runner.

    Result: after 3 such starts (not max_restarts = 20) one line names the loop, its exit and
    its last output line; it is not restarted again; the runner runs on until the timeout;
    tagvio up exits 1 and says why.
    """
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "defaults": {"backoff_s": 0.1, "max_restarts": 20},
            "services": {"runner": toy("runner"), "bad": toy("bad", "--exit-after", "0", "--code", "3")},
            "timeout_s": 20,
        },
    )
    up = UpProcess("--stack", str(stack), "--no-health")
    try:
        assert up.wait(90) == 1
        log = "\n".join(up.lines)
        loop = [line for line in up.lines if "crash loop:" in line]
        assert len(loop) == 1, log
        assert re.search(
            r"bad crash loop: exit code 3 within 10 s of each of its last 3 starts, the same way each "
            r"time: toy bad exiting with 3; not restarted again",
            loop[0],
        ), log
        assert len(re.findall(r"^up\s+\| bad (re)?started", log, re.M)) == 3, log
        assert "timeout of 20 s reached" in log and "toy runner got a stop signal" in log, log
        assert "stopped with an error: bad stopped in a crash loop" in log, log
    finally:
        up.stop()


@pytest.mark.slow
def test_up_out_creates_a_new_directory_for_the_recorder(tmp_path: Path) -> None:
    """Steps: router + the real recorder writing ${out}/recording.mcap, --out a directory that does not exist.

    Result: the directory is created, the recorder reports Health, is never restarted, and
    the recording is there after the stop.
    """
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "services": {"recorder": {"args": ["--out", "${out}/recording.mcap"]}},
        },
    )
    out = tmp_path / "new" / "run"
    up = UpProcess("--stack", str(stack), "--out", str(out))
    try:
        up.find(r"recorder reports Health", timeout=90)
        up.proc.send_signal(signal.SIGINT)
        assert up.wait(60) == 0
        assert (out / "recording.mcap").stat().st_size > 0
        assert not any("restart" in line for line in up.lines), "\n".join(up.lines)
    finally:
        up.stop()


@pytest.mark.slow
def test_up_until_exit_ends_by_itself(tmp_path: Path) -> None:
    """Steps: a stack whose ``until: {exit: job}`` service exits 0 after 1 s, beside a long runner.

    Result: tagvio up stops the rest and exits 0 without any signal.
    """
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "services": {"runner": toy("runner"), "job": toy("job", "--exit-after", "1.0")},
            "until": {"exit": "job"},
            "timeout_s": 40,
        },
    )
    up = UpProcess("--stack", str(stack))
    try:
        assert up.wait(45) == 0
        log = "\n".join(up.lines)
        assert "job finished (exit code 0): until condition met" in log
        assert "toy runner got a stop signal" in log
    finally:
        up.stop()


@pytest.mark.slow
def test_up_until_setpoint_phase_with_real_offboard(tmp_path: Path) -> None:
    """Steps: router + the real offboard service on a 3 s hover trajectory; until phase 'done'.

    Result: tagvio up sees the Setpoint phase 'done' on the bus and stops by itself, exit 0.
    """
    if not (REPO / "services" / "offboard" / "service.py").exists():
        pytest.skip("services/offboard not built yet")
    traj = tmp_path / "hover.yaml"
    traj.write_text(
        yaml.safe_dump(
            {"test": 2, "MotionStart": 0.5, "Tmotion": 0.5, "Trest": 0.5, "StartingPoint": [1.0, 1.0, -0.5]}
        )
    )
    port = free_port()
    stack = write_stack(
        tmp_path,
        {
            "router": {"listen": f"tcp/127.0.0.1:{port}"},
            "services": {"offboard": {"args": ["--trajectory", str(traj)]}},
            "until": {"setpoint_phase": "done", "hold_s": 0.5},
            "timeout_s": 40,
        },
    )
    up = UpProcess("--stack", str(stack))
    try:
        assert up.wait(45) == 0, "\n".join(up.lines)
        assert any("setpoint phase 'done': until condition met" in line for line in up.lines)
        assert any(re.match(r"^offboard\s+\| ", line) for line in up.lines)
    finally:
        up.stop()


def test_shipped_stacks_load_and_build_tagvio_run_commands() -> None:
    """Result: every configs/stack/*.yaml loads and each entry is a ``tagvio run SERVICE`` line."""
    from apps.runner import SERVICES

    files = sorted((REPO / "configs" / "stack").glob("*.yaml"))
    assert {f.stem for f in files} >= {"sim", "onboard", "ground"}
    for f in files:
        st = load_stack(f, vehicle="uav7")
        for spec in processes(st):
            argv = build_argv(spec, "python")
            assert argv[1:4] == ["-m", "apps.cli", "run"] and argv[4] in SERVICES, (f, argv)
            if spec.vehicle is not None:
                assert argv[-2:] == ["--vehicle", "uav7"]
            if spec.members:  # a group: each member with its own --vehicle
                assert argv.count("--vehicle") == len(spec.members) and argv[-2:] == ["--vehicle", "uav7"]
        r = router_spec(st)
        if r is not None:
            assert build_argv(r, "python")[4:6] == ["router", "--listen"]


def test_stack_errors_name_the_file_and_key(tmp_path: Path) -> None:
    """Result: unknown keys, unknown variables and bad --set items are ConfigErrors naming them."""
    p = write_stack(tmp_path, {"services": {"camera": {"argz": []}}})
    with pytest.raises(ConfigError, match=r"stack.yaml: services.camera: unknown keys \['argz'\]"):
        load_stack(p)
    p = write_stack(tmp_path, {"services": {"camera": {"args": ["${nope}"]}}})
    with pytest.raises(ConfigError, match=r"unknown variable \$\{nope\}"):
        load_stack(p)
    p = write_stack(tmp_path, {"services": {"camera": {}}})
    with pytest.raises(ConfigError, match="expected SERVICE.key=value"):
        load_stack(p, overrides=["rate=3"])
    with pytest.raises(ConfigError, match=r"no service named \['viz'\]"):
        load_stack(p, overrides=["viz.rate=3"])
    st = load_stack(p, overrides=["camera.rate_hz=5"], vehicle="uav3")
    assert st.services[0].args == ("--set", "rate_hz=5") and st.services[0].vehicle == "uav3"


@pytest.mark.slow
def test_children_die_with_a_killed_supervisor(tmp_path: Path) -> None:
    """Steps: start router + toy a; kill -9 tagvio up itself (no chance to clean up).

    Result: the kernel kills the children (PR_SET_PDEATHSIG): no orphans.
    """
    port = free_port()
    stack = write_stack(
        tmp_path, {"router": {"listen": f"tcp/127.0.0.1:{port}"}, "services": {"a": toy("a")}}
    )
    up = UpProcess("--stack", str(stack))
    try:
        up.expect(r"all 1 services report Health", timeout=40)
        pids = [c.pid for c in psutil.Process(up.proc.pid).children(recursive=True)]
        assert len(pids) >= 2
        names = {
            c.pid: " ".join(c.cmdline()[2:6]) for c in psutil.Process(up.proc.pid).children(recursive=True)
        }
        up.proc.kill()
        up.proc.wait()
        t_kill = time.monotonic()
        deadline = time.monotonic() + 15
        while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        print(f"children gone {time.monotonic() - t_kill:.1f} s after the supervisor was killed")
        assert [names.get(p, p) for p in pids if pid_alive(p)] == []
    finally:
        up.stop()


def test_a_group_is_one_tagvio_run_group_line_with_each_members_own_arguments(tmp_path: Path) -> None:
    """Result: the stack keeps every service; its processes have the members of a group as one
    ``tagvio run group`` spec in place of the first member (each member's args, --set
    overrides and --vehicle kept), the rest stay separate;
    misuse (unknown member, twice grouped, mixed Zenoh profiles, until.exit inside) is named."""
    doc = {
        "services": {
            "camera": {"args": ["--source", "sim"]},
            "detector": {"args": ["--set", "map=M"]},
            "viz": {},
            "px4bridge": {"args": ["--connection", "udpin:127.0.0.1:1"]},
        },
        "groups": {"onboard": {"services": ["camera", "detector", "px4bridge"], "delivery": "zenoh"}},
    }
    st = load_stack(write_stack(tmp_path, doc), vehicle="uav2", overrides=["detector.nthreads=2"])
    assert [s.name for s in st.services] == ["camera", "detector", "px4bridge", "viz"]  # all kept
    assert [s.name for s in processes(st)] == ["onboard", "viz"]
    g = processes(st)[0]
    assert g.members == ("camera", "detector", "px4bridge") and g.service == "group"
    assert build_argv(g, "python") == [
        *("python", "-m", "apps.cli", "run", "group", "--delivery", "zenoh"),
        *("--", "camera", "--source", "sim", "--vehicle", "uav2"),
        *("--", "detector", "--set", "map=M", "--set", "nthreads=2", "--vehicle", "uav2"),
        *("--", "px4bridge", "--connection", "udpin:127.0.0.1:1", "--vehicle", "uav2"),
    ]
    bad = [
        ({"g": ["camera", "nope"]}, "groups.g: no service named 'nope'"),
        ({"g": ["camera"], "h": ["camera"]}, "camera is already in group g"),
        ({"g": {"services": ["camera"], "delivery": "pigeon"}}, "delivery: expected direct or zenoh"),
    ]
    for groups, match in bad:
        with pytest.raises(ConfigError, match=match):
            load_stack(write_stack(tmp_path, {**doc, "groups": groups}))
    mixed = {
        **doc,
        "services": {**doc["services"], "viz": {"zenoh": "z.json5"}},
        "groups": {"g": ["camera", "viz"]},
    }
    with pytest.raises(ConfigError, match="same zenoh profile"):
        load_stack(write_stack(tmp_path, mixed))
    with pytest.raises(ConfigError, match="it is in group onboard"):
        load_stack(write_stack(tmp_path, {**doc, "until": {"exit": "camera"}}))


@pytest.mark.slow
def test_up_runs_a_group_and_reports_each_members_health(tmp_path: Path) -> None:
    """Steps: a stack of router + group {estimator, px4bridge} + a toy outside; SIGINT after all
    report. Result: one process for the group, each member's first Health reported by name,
    'all 2 services report Health', exit code 0."""
    port = free_port()
    map_path = str(REPO / "configs" / "maps" / "seed-737.yaml")
    doc = {
        "router": {"listen": f"tcp/127.0.0.1:{port}"},
        "services": {
            "estimator": {"args": ["--map", map_path]},
            "px4bridge": {"args": ["--connection", f"udpin:127.0.0.1:{free_port()}"]},
            "t": toy("t"),
        },
        "groups": {"pair": ["estimator", "px4bridge"]},
    }
    up = UpProcess("--stack", str(write_stack(tmp_path, doc)))
    try:
        up.expect(r"all 2 services report Health", timeout=60)
        log = "\n".join(up.lines)
        assert re.search(r"pair/estimator reports Health", log) and re.search(
            r"pair/px4bridge reports Health", log
        )
        assert len(re.findall(r"^up\s+\| pair started: pid", log, re.M)) == 1
        up.proc.send_signal(signal.SIGINT)
        assert up.wait(30) == 0
        assert re.search(r"pair stopped \(exit code 0\)", "\n".join(up.lines))
    finally:
        up.stop()


@pytest.mark.slow
def test_cpus_pins_a_service_and_a_bad_entry_names_the_key(tmp_path: Path) -> None:
    """Steps: a stack with ``cpus: [last core]`` for toy a; then one with ``cpus: [99]``.

    Result: toy a runs with exactly that affinity (read back from the kernel); the bad entry
    is refused at load with the key's path.
    """
    core = (psutil.cpu_count() or 1) - 1
    port = free_port()
    doc = {"router": {"listen": f"tcp/127.0.0.1:{port}"}, "services": {"a": {**toy("a"), "cpus": [core]}}}
    up = UpProcess("--stack", str(write_stack(tmp_path, doc)))
    try:
        up.expect(r"all 1 services report Health", timeout=40)
        kids = psutil.Process(up.proc.pid).children(recursive=True)
        toys = [c for c in kids if str(TOY) in c.cmdline()]
        assert len(toys) == 1
        assert toys[0].cpu_affinity() == [core]
    finally:
        up.stop()
    doc["services"]["a"]["cpus"] = [99]
    with pytest.raises(ConfigError, match=r"services\.a\.cpus: expected a list of core numbers"):
        load_stack(write_stack(tmp_path, doc))


def test_supervisor_adds_and_removes_services_while_it_runs(tmp_path: Path) -> None:
    """Steps: a Supervisor with no services; add a sleeper, then remove it (the benches do this).

    Result: the sleeper starts (a pid), is stopped by SIGTERM within its stop timeout and
    forgotten; a second service of the same name can then be added, and its start does not
    inherit the first one's exit code.
    """
    sleeper = (sys.executable, "-c", "import time; time.sleep(60)")
    st = UpStack.of("dynamic")
    sup = Supervisor(st, out=io.StringIO(), health=False, log_dir=tmp_path)
    thread = threading.Thread(target=sup.run, kwargs={"install_signals": False}, daemon=True)
    thread.start()
    try:
        for _ in range(2):
            sup.add(ServiceSpec(name="s", service="s", command=sleeper, restart="never", stop_timeout_s=5.0))
            deadline = time.monotonic() + 10.0
            while sup.pid("s") is None and time.monotonic() < deadline:
                time.sleep(0.01)
            pid = sup.pid("s")
            assert pid is not None and "s" not in sup.exit_codes
            with pytest.raises(ConfigError, match="runs already"):
                sup.add(ServiceSpec(name="s", service="s", command=sleeper))
            assert sup.remove("s") == -signal.SIGTERM
            assert not pid_alive(pid)
            assert [c.spec.name for c in sup.children] == []
    finally:
        sup.request_stop("test done")
        thread.join(timeout=30.0)
    assert not thread.is_alive()
