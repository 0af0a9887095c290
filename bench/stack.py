"""The live processes of a bench run, under ``tagvio up``'s Supervisor.

The benches start and stop services between runs (one deployment after another on one
router), pin them to cores and optionally profile them; the Supervisor does the process
work (process groups, death with the parent, logs, graceful stop) exactly as ``tagvio up``
does for a user, so what is measured is the stack a user runs.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import threading
import time
from pathlib import Path

from apps.up import ServiceSpec, Supervisor, port_open
from apps.up import Stack as UpStack
from tagvio.ports import free_tcp_port, free_udp_port


class BenchStack:
    """A private router plus the services of the runs, each ``tagvio run`` with its log in ``workdir``."""

    def __init__(self, workdir: Path, profile_dir: Path | None = None) -> None:
        """Start the supervisor and its router on a free port (returns once the router listens)."""
        self.workdir = workdir
        self.profile_dir = profile_dir
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.bridge_port = free_udp_port()
        stack = UpStack.of("bench", router_listen=self.endpoint)
        env = {**os.environ, "TAGVIO_LOG": "WARNING"}
        self._started: dict[str, int] = {}
        self.sup = Supervisor(
            stack, out=io.StringIO(), env=env, health=False, log_dir=workdir, on_start=self._on_start
        )
        self._thread = threading.Thread(target=self.sup.run, kwargs={"install_signals": False}, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 30.0
        while not port_open(self.endpoint) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not port_open(self.endpoint):
            raise RuntimeError(f"the bench router did not listen at {self.endpoint} in 30 s")

    def _on_start(self, name: str) -> None:
        self._started[name] = self._started.get(name, 0) + 1

    def start(
        self, name: str, *args: str, cpus: set[int] | None = None, env: dict[str, str] | None = None
    ) -> None:
        """Start ``tagvio run <args>`` as ``name`` (under cProfile when profiling; on ``cpus``; more ``env``)."""
        command: tuple[str, ...] = ()
        if self.profile_dir is not None:
            prof = ("-m", "cProfile", "-o", str(self.profile_dir / f"{name}.prof"))
            command = (sys.executable, *prof, "-m", "apps.cli", "run", *args)
        before = self._started.get(name, 0)
        self.sup.add(
            ServiceSpec(
                name=name,
                service=args[0],
                args=tuple(args[1:]),
                env=env or {},
                restart="never",
                stop_timeout_s=8.0,
                command=command,
                cpus=frozenset(cpus or ()),
            )
        )
        deadline = time.monotonic() + 10.0
        while self._started.get(name, 0) == before and time.monotonic() < deadline:
            time.sleep(0.005)

    def pin_router(self, cpus: set[int] | None) -> None:
        """Put every thread of the router on ``cpus`` (None: back on every core)."""
        pid = self.sup.pid("router")
        if pid is None:
            return
        target = cpus or set(range(os.cpu_count() or 1))
        for task in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(task.name), target)

    def stop(self, name: str) -> None:
        """SIGTERM one service, SIGKILL after 8 s."""
        with contextlib.suppress(KeyError):
            self.sup.remove(name)

    def close(self) -> None:
        """Stop every service, then the router."""
        self.sup.request_stop("bench done")
        self._thread.join(timeout=60.0)

    def pids(self) -> dict[str, int]:
        """The running processes by name, the router included."""
        names = ["router", *(c.spec.name for c in self.sup.children)]
        return {n: pid for n in names if (pid := self.sup.pid(n)) is not None}

    def cpu_s(self) -> dict[str, float]:
        """CPU seconds (user + system, all threads) used so far by each process."""
        import psutil

        out = {}
        for n, pid in self.pids().items():
            with contextlib.suppress(psutil.Error):
                t = psutil.Process(pid).cpu_times()
                out[n] = t.user + t.system
        return out

    def exited(self) -> dict[str, int]:
        """Exit code of each service of the runs that ended by itself."""
        return {
            c.spec.name: code
            for c in list(self.sup.children)
            if c.done and (code := self.sup.exit_codes.get(c.spec.name)) is not None
        }
