"""PX4 SITL as a child process: a fresh working directory, our parameters at boot, a clean stop.

``PX4_SITL_DIR`` names a directory with ``bin/px4`` and ``etc/`` (../shared/px4-sitl here, or
``build/px4_sitl_default`` of a PX4 build). :class:`Px4Sitl` is a context manager:

1. makes a temporary working directory (PX4 keeps parameters.bson, dataman and ``log/`` there,
   so every flight starts from defaults) with ``bin/`` holding ``px4`` and one ``px4-<module>``
   symlink per shell command (PX4's shell clients are the same binary, dispatched by name);
2. starts ``bin/px4 -d etc`` with ``PX4_SYS_AUTOSTART`` (10040 = SIH quadrotor), ``HEADLESS=1``
   and ``PX4_PARAM_<NAME>`` for every parameter of our .params file: PX4's rcS applies those
   before any module starts, so EKF2 reads them at boot (no set/save/restart cycle);
3. waits for "Startup script returned successfully" (an error or exit raises Px4Error with the
   tail of PX4's output, which is kept in ``px4.log`` beside the ULog);
4. on exit runs ``px4-shutdown`` and, if PX4 is still there after 5 s, SIGKILLs it: it never
   outlives the flight (a second instance would refuse to start).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import IO

from tagvio.errors import TagvioError
from tagvio.px4params import Param, sitl_env

REPO = Path(__file__).resolve().parents[1]
AIRFRAME_SIH_QUADX = 10040
# The links of instance 0 (etc/init.d-posix/px4-rc.mavlink): PX4's local port -> the port it sends to.
ONBOARD_REMOTE_PORT = 14540
GCS_REMOTE_PORT = 14550
SIH_DISPLAY_LOCAL_PORT = 19450
SIH_DISPLAY_REMOTE_PORT = 19410
READY_LINE = "Startup script returned successfully"


class Px4Error(TagvioError):
    """PX4 SITL is missing, would not start or failed a shell command."""


def find_sitl_dir(env: dict[str, str] | None = None) -> Path | None:
    """``PX4_SITL_DIR`` if it holds bin/px4 and etc/, else ../shared/px4-sitl beside the clone, else None."""
    e = os.environ if env is None else env
    cands = [Path(e["PX4_SITL_DIR"])] if e.get("PX4_SITL_DIR") else []
    cands.append(REPO.parent / "shared" / "px4-sitl")
    for c in cands:
        if (c / "bin" / "px4").is_file() and (c / "etc").is_dir():
            return c.resolve()
    return None


def require_sitl_dir() -> Path:
    """:func:`find_sitl_dir` or a Px4Error saying how to point at PX4."""
    d = find_sitl_dir()
    if d is None:
        raise Px4Error(
            "PX4 SITL not found: set PX4_SITL_DIR to a directory with bin/px4 and etc/ "
            "(PX4-Autopilot's build/px4_sitl_default after `make px4_sitl_default`)"
        )
    return d


class Px4Sitl:
    """One PX4 SITL instance (see the module docstring); ``workdir`` holds its logs."""

    def __init__(
        self,
        params: list[Param],
        *,
        sitl_dir: Path | None = None,
        airframe: int = AIRFRAME_SIH_QUADX,
        workdir: Path | None = None,
        extra_env: dict[str, str] | None = None,
        simulator: str = "sihsim",
    ) -> None:
        self.sitl_dir = sitl_dir or require_sitl_dir()
        self.params = params
        self.airframe = airframe
        self._own_dir = workdir is None
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="tagvio-px4-"))
        self.extra_env = extra_env or {}
        self.simulator = simulator
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    # -- start / stop ---------------------------------------------------------------------

    def _populate_bin(self) -> Path:
        bin_dir = self.workdir / "bin"
        bin_dir.mkdir(parents=True, exist_ok=True)
        px4 = self.sitl_dir / "bin" / "px4"
        for f in (self.sitl_dir / "bin").iterdir():
            target = bin_dir / f.name
            if target.exists() or target.is_symlink():
                continue
            if f.name.endswith(".sh"):
                shutil.copy(f, target)
            else:  # px4 and every px4-<module>: the one binary, dispatched by its name
                target.symlink_to(px4)
        return bin_dir

    @property
    def env(self) -> dict[str, str]:
        """The environment of PX4 and its shell clients."""
        bin_dir = self.workdir / "bin"
        return {
            **os.environ,
            "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
            "PX4_SYS_AUTOSTART": str(self.airframe),
            "PX4_SIMULATOR": self.simulator,
            "HEADLESS": "1",
            **sitl_env(self.params),
            **self.extra_env,
        }

    def start(self, timeout: float = 60.0, *, wait: bool = True) -> None:
        """Start PX4 and wait until its startup script has run (``wait=False``: poll :meth:`ready`).

        simulator_mavlink airframes (10016) need ``wait=False``: their startup waits for the
        simulator, which must then step PX4's lockstep clock until :meth:`ready`.
        """
        bin_dir = self._populate_bin()
        self._log = open(self.workdir / "px4.log", "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [str(bin_dir / "px4"), "-d", str(self.sitl_dir / "etc")],
            cwd=self.workdir,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        if not wait:
            return
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.ready():
                return
            time.sleep(0.1)
        self.stop()
        raise Px4Error(f"PX4 SITL not up within {timeout} s:\n{self.tail()}")

    def ready(self) -> bool:
        """True once PX4's startup script has run; Px4Error (PX4 stopped) if it failed or exited."""
        text = self.output()
        if READY_LINE in text:
            return True
        if (
            self.proc is None
            or self.proc.poll() is not None
            or "Startup script returned with return value" in text
        ):
            self.stop()
            raise Px4Error(f"PX4 SITL failed to start:\n{self.tail()}")
        return False

    def stop(self) -> int | None:
        """px4-shutdown, then SIGKILL what is left after 5 s; returns PX4's exit code."""
        p = self.proc
        if p is not None and p.poll() is None:
            try:
                self.shell("shutdown", timeout=5.0, check=False)
                p.wait(timeout=5.0)
            except (subprocess.TimeoutExpired, Px4Error):
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        return None if p is None else p.returncode

    def finish(self, out: Path) -> None:
        """Stop PX4, keep its newest ULog (``px4.ulg``) and console (``px4.log``) in ``out``, clean up."""
        self.stop()
        logs = self.ulogs()
        if logs:
            shutil.copy(logs[-1], out / "px4.ulg")
        shutil.copy(self.workdir / "px4.log", out / "px4.log")
        self.cleanup()

    def cleanup(self) -> None:
        """Remove the working directory if we made it (call after copying the logs out)."""
        if self._own_dir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Px4Sitl:
        self.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # -- shell, logs -------------------------------------------------------------------------

    def shell(self, command: str, *args: str, timeout: float = 10.0, check: bool = True) -> str:
        """Run ``px4-<command> args...`` against this instance; its output (Px4Error if it fails)."""
        exe = self.workdir / "bin" / f"px4-{command}"
        try:
            r = subprocess.run(
                [str(exe), *args],
                cwd=self.workdir,
                env=self.env,
                capture_output=True,
                timeout=timeout,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as err:
            raise Px4Error(f"px4-{command} {' '.join(args)}: {err}") from err
        out = (r.stdout + r.stderr).decode(errors="replace")
        if check and r.returncode != 0:
            raise Px4Error(f"px4-{command} {' '.join(args)} exited {r.returncode}: {out.strip()[-500:]}")
        return out

    def param(self, name: str) -> str:
        """A parameter's current value as PX4's shell prints it."""
        return self.shell("param", "show", "-q", name).strip().splitlines()[0]

    def output(self) -> str:
        """PX4's console output so far."""
        try:
            return (self.workdir / "px4.log").read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 30) -> str:
        """The last ``n`` lines of PX4's console."""
        return "\n".join(self.output().splitlines()[-n:])

    def ulogs(self) -> list[Path]:
        """The ULog files written so far, oldest first."""
        return sorted((self.workdir / "log").glob("*/*.ulg"))
