"""``tagvio run group``: several services in one process, on one Zenoh session.

    tagvio run group [--delivery direct|zenoh] -- camera ARGS... -- detector ARGS... -- ...

Each member is the same ServiceDef its own ``tagvio run SERVICE ARGS`` runs
(tagvio/service.py): the same parser, setup, build and loop, each on a Bus of its own (its
own Health key ``tagvio/<v>/health/<instance>`` and counters) over the one shared session.
Messages between members go as ``--delivery`` says (tagvio/bus.py): ``direct`` hands the
message dict over in-process and encodes it only for subscribers outside the process;
``zenoh`` lets Zenoh deliver the session's own publications (encoded, decoded, validated as
between processes). Anything outside the group sees every key either way.

Each member's loop runs in a thread of its own. The process ends when every member has
ended, or as soon as one fails (a non-zero exit code or an exception): then the others
are stopped and its code is the group's. Exit codes as for one service: 0 stopped or
finished, 1 a member failed, 2 a bad config of any member (nothing started).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import threading
from collections.abc import Sequence
from typing import Any, Literal

from tagvio.errors import ConfigError, TagvioError
from tagvio.service import (
    EXIT_CONFIG,
    EXIT_FAILED,
    EXIT_OK,
    Prepared,
    Running,
    ServiceDef,
    open_service,
    prepare,
    settle_heap,
    stop_on_signals,
)

log = logging.getLogger("tagvio.group")

Delivery = Literal["direct", "zenoh"]
SEPARATOR = "--"


def split_members(argv: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """(group options, [[service, args...], ...]) of ``OPTIONS -- SERVICE ARGS -- SERVICE ARGS``."""
    chunks: list[list[str]] = [[]]
    for a in argv:
        if a == SEPARATOR:
            chunks.append([])
        else:
            chunks[-1].append(a)
    members = [c for c in chunks[1:] if c]
    return chunks[0], members


def definition(service: str) -> ServiceDef:
    """The ServiceDef of ``services/<service>/service.py`` (ConfigError if it has none)."""
    try:
        module = importlib.import_module(f"services.{service}.service")
    except ModuleNotFoundError as err:
        raise ConfigError(f"group: no service named {service!r}") from err
    found = getattr(module, "SERVICE", None)
    if not isinstance(found, ServiceDef):
        raise ConfigError(f"group: service {service!r} cannot run in a group (no ServiceDef)")
    return found


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="tagvio run group", description="several services in one process: -- SERVICE ARGS -- ..."
    )
    ap.add_argument(
        "--delivery",
        choices=("direct", "zenoh"),
        default="direct",
        help="between members: the dict handed over (direct, default) or through Zenoh",
    )
    return ap


class Group:
    """The members of one group on one session: build them all, run them in threads, close them."""

    def __init__(self, members: Sequence[Prepared], delivery: Delivery, session: Any = None) -> None:
        from tagvio.bus import Bus, BusProfile, LocalHub

        self.delivery = delivery
        self._own = session is None
        if session is None:
            import zenoh

            session = zenoh.open(BusProfile.from_env().to_config())
        self.session = session
        hub = LocalHub() if delivery == "direct" else None
        self.buses: list[Any] = []
        self.running: list[tuple[str, Running]] = []
        try:
            for p in members:
                bus = Bus(
                    p.definition.service, vehicle=p.vehicle, instance=p.instance, session=session, hub=hub
                )
                self.buses.append(bus)
                self.running.append((p.name, open_service(p, bus)))
        except BaseException:
            self.close()
            raise

    def run(self, stop: threading.Event) -> int:
        """Every member's loop in a thread until all end or one fails; the group's exit code."""
        codes: dict[str, int] = {}

        def loop(name: str, svc: Running) -> None:
            try:
                codes[name] = svc.run(stop)
            except Exception:
                log.exception("group: %s failed", name)
                codes[name] = EXIT_FAILED
            if codes[name] != EXIT_OK:
                log.error("group: %s ended with code %d: stopping the group", name, codes[name])
                stop.set()

        threads = [threading.Thread(target=loop, args=m, name=f"group-{m[0]}") for m in self.running]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():  # a timed join: the main thread keeps handling signals
                t.join(0.2)
        return next((c for c in codes.values() if c != EXIT_OK), EXIT_OK)

    def close(self) -> None:
        """Close every member, then its Bus, then the session."""
        for name, svc in reversed(self.running):
            try:
                svc.close()
            except Exception:  # one member's close must not keep the others open
                log.exception("group: closing %s failed", name)
        for bus in reversed(self.buses):
            bus.close()
        if self._own:
            self.session.close()


def main(argv: Sequence[str]) -> int:
    """``tagvio run group``: see the module docstring."""
    opts, members = split_members(argv)
    a = _parser().parse_args(opts)
    try:
        if not members:
            raise ConfigError("group: no members (tagvio run group -- SERVICE ARGS -- SERVICE ARGS ...)")
        prepared = [prepare(definition(m[0]), m[1:]) for m in members]
        raw = [p.name for p in prepared if not p.definition.direct_ok]
        if raw and a.delivery == "direct":
            raise ConfigError(f"group: {raw} read raw Zenoh samples: use --delivery zenoh for this group")
        names = [p.name for p in prepared]
        if len(set(names)) != len(names):
            raise ConfigError(f"group: two members with one instance name: {names}")
    except TagvioError as err:
        log.error("%s", err)
        return EXIT_CONFIG
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        group = Group(prepared, a.delivery)
    except TagvioError as err:
        log.error("%s", err)
        return EXIT_CONFIG
    log.info("group of %s, delivery %s", ", ".join(names), a.delivery)
    settle_heap()  # every member is built: freeze what they built (tagvio.service.settle_heap)
    try:
        return group.run(stop)
    finally:
        group.close()
