"""compose.yaml and the Dockerfile, checked without a Docker engine.

compose.yaml is validated against the Compose Specification's JSON Schema
(tests/data/compose-spec, Apache-2.0), then every tagvio container's command is run here
as a local process, translated the way the container network would resolve it (service
host names -> 127.0.0.1, the router -> this test's router, /app/runs -> a temp folder,
MAVLink ports -> free ports): each must start, publish Health and stop cleanly.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
import yaml
from conftest import DATA, REPO, free_udp_port

from apps.group import split_members
from apps.runner import SERVICES
from apps.up import load_stack, processes, service_exists

COMPOSE = REPO / "compose.yaml"


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def tagvio_services(doc: dict) -> dict[str, dict]:
    return {n: s for n, s in doc["services"].items() if s.get("image", "").startswith("tagvio")}


def test_compose_validates_against_the_compose_spec_schema() -> None:
    """Result: compose.yaml is valid Compose; a broken variant is rejected (the check can fail)."""
    schema = json.loads((DATA / "compose-spec" / "compose-spec.json").read_text())
    # the file says draft-07 (its $schema URL lacks the '#' jsonschema looks up): say it explicitly
    jsonschema.Draft7Validator.check_schema(schema)
    validator = jsonschema.Draft7Validator(schema)
    doc = compose()
    validator.validate(doc)
    bad = json.loads(json.dumps(doc))
    bad["services"]["sim"]["restart"] = ["on-failure"]
    bad["services"]["zenohd"]["comand"] = ["typo"]
    assert len(list(validator.iter_errors(bad))) == 2


def test_compose_is_the_sim_stack_with_a_zenohd_router() -> None:
    """Result: the same services and options as configs/stack/sim.yaml, one per container, one
    image, a zenohd router every service connects to, configs mounted from ./configs."""
    doc = compose()
    router = doc["services"]["zenohd"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert "tcp/0.0.0.0:7447" in router["command"]
    svcs = tagvio_services(doc)
    stack = load_stack(REPO / "configs" / "stack" / "sim.yaml")
    procs = processes(stack)
    assert set(svcs) == {s.name for s in procs}
    for name, s in svcs.items():
        cmd = s["command"]
        spec = next(x for x in procs if x.name == name)
        if spec.members:  # a group container: the group of the stack file, member by member
            assert cmd[:3] == ["tagvio", "run", "group"], cmd
            assert [m[0] for m in split_members(cmd[3:])[1]] == list(spec.member_services)
        else:
            assert cmd[:3] == ["tagvio", "run", name] and name in SERVICES, cmd
        assert s["environment"]["TAGVIO_ZENOH_CONNECT"] == "tcp/zenohd:7447"
        assert "zenohd" in s["depends_on"]
        assert "./configs:/app/configs:ro" in s["volumes"]
        set_keys = lambda args: sorted(a.split("=")[0] for a in args if "=" in a)  # noqa: E731
        assert set_keys(cmd) == set_keys(spec.args), name
        for arg in cmd:
            for path in re.findall(r"configs/[\w/.\-]+", arg):
                assert (REPO / path).exists(), (name, path)
    assert tagvio_services(doc)["offboard"]["restart"] == "no"


def test_dockerfile_copies_what_exists_and_runs_tagvio() -> None:
    """Result: every COPY source exists (a wildcard matches a file), the base Python satisfies
    requires-python, CMD is tagvio."""
    text = (REPO / "Dockerfile").read_text()
    for m in re.finditer(r"^COPY (.+) \S+$", text, re.M):
        for src in m.group(1).split():
            assert (REPO / src).exists() or any(REPO.glob(src)), src
    base = re.search(r"^FROM python:(\d+)\.(\d+)", text, re.M)
    assert base and (int(base.group(1)), int(base.group(2))) >= (3, 11)
    assert re.search(r'^CMD \["tagvio"', text, re.M)
    ignored = (REPO / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored


def _local_argv(cmd: list[str], out: Path, udp: dict[str, int]) -> list[str]:
    """A container command as a local process: hosts -> 127.0.0.1, ports -> free ones, runs/ -> out."""
    argv = [sys.executable, "-m", "apps.cli", *cmd[1:]]
    res = []
    for a in argv:
        a = a.replace("runs/compose", str(out))
        a = re.sub(r"\b(0\.0\.0\.0|px4bridge|onboard|sim|zenohd)(?=:\d)", "127.0.0.1", a)
        for port, free in udp.items():
            a = a.replace(f":{port}", f":{free}")
        res.append(a)
    return res


@pytest.mark.slow
def test_every_container_command_runs_locally(zenoh_router: str, tmp_path: Path) -> None:
    """Steps: run every tagvio container's command as a local process on this test's router.

    Result: each built service starts, reports Health on tagvio/uav0/health/*, and exits 0 on
    SIGTERM; services whose module is not built yet are listed and the test skips on them.
    """
    from tagvio import keys
    from tagvio.bus import Bus

    svcs = tagvio_services(compose())
    built = {n: s for n, s in svcs.items() if service_exists(s["command"][2])}
    missing = sorted(set(svcs) - set(built))
    udp = {14540: free_udp_port(), 14580: free_udp_port()}
    env = {
        **os.environ,
        "TAGVIO_ZENOH_CONNECT": zenoh_router,
        "PYTHONUNBUFFERED": "1",
        "TAGVIO_ZENOH_MODE": "client",
    }
    expect = set()  # the Health 'service' names: a group container's are its members'
    for n, s in built.items():
        expect |= {m[0] for m in split_members(s["command"][3:])[1]} if s["command"][2] == "group" else {n}
    seen: dict[str, str] = {}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    with Bus("test", vehicle="uav0") as bus:
        bus.subscribe(keys.health("uav0", "*"), lambda m, k: seen.setdefault(m["service"], m["state"]))
        try:
            for name, s in built.items():
                procs[name] = subprocess.Popen(
                    _local_argv(s["command"], tmp_path, udp),
                    cwd=REPO,
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                )
            deadline = time.monotonic() + 90  # eight interpreters importing numpy/cv2/rerun on 2 cores
            while time.monotonic() < deadline and not expect <= set(seen):
                if any(p.poll() not in (None, 0) for p in procs.values()):
                    break
                time.sleep(0.2)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            errs = {}
            for name, p in procs.items():
                try:
                    _, err = p.communicate(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    _, err = p.communicate()
                errs[name] = err.decode(errors="replace")[-2000:]
    codes = {n: p.returncode for n, p in procs.items()}
    assert all(c == 0 for c in codes.values()), (codes, {n: e for n, e in errs.items() if codes[n]})
    assert expect <= set(seen), (sorted(seen), errs)
    if missing:
        pytest.skip(f"ran {sorted(built)}; not built yet: {missing}")
