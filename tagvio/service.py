"""One way to run a service: arguments, config, signals, exit codes, and several in one process.

Every ``services/<name>/service.py`` describes itself as a :class:`ServiceDef`: a parser, a
``setup`` (arguments -> config, everything that can fail before a session opens) and a
``build`` (config + an open :class:`~tagvio.bus.Bus` -> a running service object with
``run(stop)`` and ``close()``). ``main(argv)`` of the service is ``service_main(DEF, argv)``;
``apps/group.py`` runs several ServiceDefs on one Zenoh session in one process through the
same ``setup``/``build``/``run`` path (see configs/stack/README.md, "Groups").

Exit codes of every ``tagvio run SERVICE`` (one rule, tested in tests/core/test_service.py):

- 0: stopped on request (SIGINT/SIGTERM) or finished as configured (the camera at the end of
  its input with ``on_end=exit``, offboard with ``exit_when_done``);
- 1: it ran and failed (a camera source gone for good, ``on_end=fail``);
- 2: bad arguments or config: it never started. argparse's own usage errors are 2 too, so a
  supervisor can tell "fix the stack file" (2) from "this may work after a restart" (1).
"""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from tagvio.errors import TagvioError

if TYPE_CHECKING:
    from tagvio.bus import Bus

log = logging.getLogger("tagvio.service")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CONFIG = 2


class Running(Protocol):
    """A built service: its loop runs in ``run`` until ``stop`` is set; ``close`` frees what it holds."""

    def run(self, stop: threading.Event) -> int:
        """The service loop; returns the exit code (EXIT_OK or EXIT_FAILED)."""
        ...

    def close(self) -> None:
        """Free devices and native resources (the Bus is closed by whoever opened it)."""
        ...


def _no_instance(_args: argparse.Namespace, _config: Any) -> str | None:
    return getattr(_args, "instance", None)


def _always(_config: Any) -> bool:
    return True


@dataclass(frozen=True)
class ServiceDef:
    """How to start one service; see the module docstring.

    ``setup`` raises TagvioError (or ValueError from a config's own checks) for a bad config;
    it may start work that overlaps with the session opening (the camera's renderer).
    ``build`` may raise TagvioError too (a map that a query returned unusable, ...).
    ``instance`` names the Health key ``tagvio/<v>/health/<instance>`` (None: the service name).
    ``uses_bus(config)`` False: no session at all, ``build(config, None)`` (the sim's --no-bus).
    ``direct_ok`` False: it reads raw Zenoh samples (the recorder), so a group with delivery
    ``direct`` (whose hand-over bypasses Zenoh) cannot hold it.
    """

    service: str
    parser: Callable[[], argparse.ArgumentParser]
    setup: Callable[[argparse.Namespace], Any]
    build: Callable[[Any, Any], Running]
    instance: Callable[[argparse.Namespace, Any], str | None] = _no_instance
    uses_bus: Callable[[Any], bool] = _always
    direct_ok: bool = True


@dataclass(frozen=True)
class Prepared:
    """A service with its arguments parsed and its config set up, ready for a Bus."""

    definition: ServiceDef
    config: Any
    vehicle: str
    instance: str | None

    @property
    def name(self) -> str:
        """Its Health source name."""
        return self.instance or self.definition.service


def prepare(definition: ServiceDef, argv: Sequence[str]) -> Prepared:
    """Parse ``argv`` and set the service up; ConfigError (a TagvioError) on a bad config.

    argparse exits with code 2 itself on unknown options (SystemExit), as for every command.
    """
    args = definition.parser().parse_args(list(argv))
    try:
        config = definition.setup(args)
    except ValueError as err:  # a frozen config's __post_init__ check
        from tagvio.errors import ConfigError

        raise ConfigError(f"{definition.service}: {err}") from err
    vehicle = getattr(args, "vehicle", None)
    if not vehicle:
        from tagvio import keys

        vehicle = keys.DEFAULT_VEHICLE
    return Prepared(definition, config, vehicle, definition.instance(args, config))


def open_service(prepared: Prepared, bus: Bus) -> Running:
    """Build the service on ``bus`` and start its Health; the caller runs and closes it."""
    svc = prepared.definition.build(prepared.config, bus)
    bus.start_health()
    return svc


# allocations net of frees before a young collection (CPython's default: 700); see settle_heap
YOUNG_GC_THRESHOLD = 10_000


def settle_heap() -> None:
    """Collect once, then move every object alive after start-up out of the collector's reach.

    Why: what a service builds at start-up (the map, the detector's decode table, pymavlink's
    message classes, numpy, Zenoh) lives for the whole run, and every full (generation 2)
    collection traversed all of it with the GIL held: 26-37 ms every ~6 s in a composed
    group at 20 Hz (measured 2026-12-17 with gc.callbacks), so a frame in flight then was
    late by as much. ``gc.freeze()`` (CPython >= 3.7) puts those objects in a permanent
    generation; collections then scan only what the run itself allocates. Called once, after
    the service (or every member of a group) is built and before its loop starts, by a
    process that is the service (it is global: a test that runs a service in its own process
    keeps its collector as it is).

    The youngest generation's threshold is raised from 700 to :data:`YOUNG_GC_THRESHOLD`:
    a frame's messages (Detections of ~50 tags, the estimator's candidates) hold more than
    700 container objects at their peak, so at 700 a young collection ran in 0.91 of the
    frames and traversed that frame's live messages (~40 us a frame in-process; 2026-12-18,
    detector core + multitag on 720 frames). Those objects are freed by reference counting a
    moment later; above their peak the young collections only meet what outlives the frame.
    """
    gc.collect()
    gc.freeze()
    gc.set_threshold(YOUNG_GC_THRESHOLD, *gc.get_threshold()[1:])
    log.debug(
        "start-up heap settled: %d objects frozen out of the collector, young threshold %d",
        gc.get_freeze_count(),
        gc.get_threshold()[0],
    )


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (the loops end, sessions close, exit code 0)."""

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def service_main(definition: ServiceDef, argv: Sequence[str], stop: threading.Event | None = None) -> int:
    """``tagvio run SERVICE``: parse, set up, open a Bus, build, run until stopped; the exit code.

    A bad config (at setup, a Zenoh profile that does not open, or while building) is one
    log line and exit code 2.
    ``stop``: an event the caller sets to stop the service (tests); default: a new one that
    SIGINT/SIGTERM set, and the process is the service's: its start-up heap is frozen
    (:func:`settle_heap`) before the loop starts.
    """
    try:
        prepared = prepare(definition, argv)
    except TagvioError as err:
        log.error("%s: %s", definition.service, err)
        return EXIT_CONFIG
    own_process = stop is None
    if stop is None:
        stop = threading.Event()
        stop_on_signals(stop)
    if not definition.uses_bus(prepared.config):
        return _run(definition.build(prepared.config, None), stop, own_process)
    from tagvio.bus import Bus  # after setup: the detector builds its decode table meanwhile

    try:
        bus = Bus(definition.service, vehicle=prepared.vehicle, instance=prepared.instance)
    except TagvioError as err:
        log.error("%s: %s", prepared.name, err)
        return EXIT_CONFIG
    with bus:
        try:
            svc = open_service(prepared, bus)
        except TagvioError as err:
            log.error("%s: %s", prepared.name, err)
            return EXIT_CONFIG
        return _run(svc, stop, own_process)


def _run(svc: Running, stop: threading.Event, settle: bool) -> int:
    if settle:
        settle_heap()
    try:
        return svc.run(stop)
    finally:
        svc.close()
