"""Shared fixtures: a real Zenoh router on a free loopback port, and service processes.

Every live test talks through its own router (``zenoh_router``) so tests never see each
other's traffic; processes get ``TAGVIO_ZENOH_CONNECT`` pointing at it. Nothing leaves
127.0.0.1 (multicast scouting is off in every tagvio profile).
"""

from __future__ import annotations

import ast
import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pupil_apriltags
import pytest
from hypothesis import settings

from tagvio.ports import free_tcp_port as free_port
from tagvio.ports import (
    free_udp_port,  # noqa: F401 (re-exported for tests)
    wait_tcp_port,
)

REPO = Path(__file__).resolve().parent.parent
# no per-example deadline: the machine is shared (CI runs on 2 cores); speed lives in make bench
settings.register_profile("tagvio", deadline=None)
settings.load_profile("tagvio")


def _destroy_detector_first(self: pupil_apriltags.Detector) -> None:
    """pupil-apriltags 1.0.4's __del__ frees the families before the detector that uses them.

    That use-after-free segfaults a test process now and then. Tests that call the bare
    library (as the independent reference) get this corrected teardown: detector first.
    """
    if self.tag_detector_ptr is None:
        return
    self.libc.apriltag_detector_destroy.restype = None
    self.libc.apriltag_detector_destroy(self.tag_detector_ptr)
    self.tag_detector_ptr = None
    for family, ptr in self.tag_families.items():
        destroy = getattr(self.libc, f"{family}_destroy")
        destroy.restype = None
        destroy(ptr)
    self.tag_families = {}


pupil_apriltags.Detector.__del__ = _destroy_detector_first  # type: ignore[method-assign]
DATA = Path(__file__).resolve().parent / "data"


class Procs:
    """Child processes of one test, always terminated (then killed) at teardown."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, *args: str, env: dict[str, str] | None = None, **kw: object) -> subprocess.Popen[bytes]:
        """Start ``python -m apps.cli ARGS...`` (or a full argv if args[0] ends in .py)."""
        argv = (
            [sys.executable, *args] if args[0].endswith(".py") else [sys.executable, "-m", "apps.cli", *args]
        )
        p = subprocess.Popen(
            argv,
            env={**self.env, **(env or {})},
            cwd=REPO,
            stdout=kw.pop("stdout", subprocess.PIPE),
            stderr=kw.pop("stderr", subprocess.PIPE),
            **kw,  # type: ignore[arg-type]
        )
        self.procs.append(p)
        return p

    def stop_all(self) -> None:
        """SIGTERM everything, then SIGKILL what did not exit within 3 s."""
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 3.0
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for stream in (p.stdin, p.stdout, p.stderr):
                if stream is not None:
                    stream.close()


def modules_imported(code: str, names: Sequence[str]) -> list[str]:
    """Which of ``names`` a fresh interpreter has imported once it ran ``code``.

    For start-up budgets: a module that must not pull a heavy package in at import time.
    """
    probe = f"{code}\nimport sys\nprint(sorted(m for m in {list(names)!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True)
    return list(ast.literal_eval(out.stdout.strip().splitlines()[-1]))


class Inbox:
    """Messages from a subscription (``bus.subscribe(key, inbox.put)``), waited on with a deadline."""

    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []
        self._cv = threading.Condition()

    def put(self, msg: dict[str, Any], _key: str) -> None:
        with self._cv:
            self.items.append(msg)
            self._cv.notify_all()

    def wait_for(self, pred: Any, timeout: float) -> dict[str, Any] | None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for m in self.items:
                    if pred(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)


@contextlib.contextmanager
def private_router() -> Iterator[str]:
    """A Zenoh router process on a free loopback port for the duration; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    p = subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "run", "router", "--listen", endpoint],
        env={**os.environ, "TAGVIO_ZENOH_CONNECT": endpoint},
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_tcp_port(port, 15.0)
        yield endpoint
    finally:
        p.terminate()
        try:
            p.wait(timeout=3)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture
def zenoh_router(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A private router (see private_router); sets TAGVIO_ZENOH_CONNECT for this test."""
    with private_router() as endpoint:
        monkeypatch.setenv("TAGVIO_ZENOH_CONNECT", endpoint)
        yield endpoint


@pytest.fixture
def procs(zenoh_router: str) -> Iterator[Procs]:
    """Start tagvio processes connected to this test's router; all stopped at teardown."""
    env = {**os.environ, "TAGVIO_ZENOH_CONNECT": zenoh_router, "PYTHONUNBUFFERED": "1"}
    p = Procs(env)
    try:
        yield p
    finally:
        p.stop_all()
