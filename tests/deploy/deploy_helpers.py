"""Shared helpers of the deployment tests: run ``tagvio up`` as a process and read its lines."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TOY = REPO / "tests" / "deploy" / "toy_service.py"


class LineProcess:
    """A process (``argv``) with its merged output read line by line in a thread."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def expect(self, pattern: str, timeout: float = 20.0) -> re.Match[str]:
        """Wait for a line matching ``pattern`` (regex search); AssertionError with the log on timeout."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(
                    f"no line matching {pattern!r} in {timeout} s; log:\n" + "\n".join(self.lines)
                )
            try:
                line = self._q.get(timeout=remaining)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"tagvio up ended before {pattern!r}; log:\n" + "\n".join(self.lines))
            m = rx.search(line)
            if m:
                return m

    def find(self, pattern: str, timeout: float = 60.0, since: int = 0) -> re.Match[str]:
        """Wait until a line from index ``since`` on matches ``pattern``, in whatever order the processes printed.

        (:meth:`expect` reads the lines in order; this one searches every line seen, so lines
        of different processes may arrive in any order.) AssertionError with the log on timeout.
        """
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            for line in self.lines[since:]:
                m = rx.search(line)
                if m:
                    return m
            if time.monotonic() > deadline or (self.proc.poll() is not None and not self._t.is_alive()):
                raise AssertionError(
                    f"no line matching {pattern!r} in {timeout} s; log:\n" + "\n".join(self.lines)
                )
            time.sleep(0.05)

    def wait(self, timeout: float = 20.0) -> int:
        """Wait for exit; the return code."""
        code = self.proc.wait(timeout=timeout)
        self._t.join(timeout=2.0)
        self._close()
        return code

    def _close(self) -> None:
        if self.proc.stdout is not None and not self._t.is_alive():
            self.proc.stdout.close()

    def stop(self) -> None:
        """Best-effort cleanup: SIGINT, then kill."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._t.join(timeout=2.0)
        self._close()


class UpProcess(LineProcess):
    """``python -m apps.cli up ARGS``."""

    def __init__(self, *args: str, env: dict[str, str] | None = None, prefix: tuple[str, ...] = ()) -> None:
        super().__init__([*prefix, sys.executable, "-m", "apps.cli", "up", *args], env=env)


def pid_alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
