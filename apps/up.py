"""``tagvio up``: run a stack of tagvio services as supervised child processes.

A stack file (``configs/stack/<profile>.yaml``) names the services, their arguments, the
Zenoh router (if this machine hosts it) and an optional ``until`` condition. ``tagvio up``

1. starts the router (``tagvio run router --listen EP [--config F]``) and waits for its port,
   or uses the one already listening there;
2. starts every service as ``python -m apps.cli run SERVICE ARGS... [--vehicle V]`` in its
   own process group, with ``PYTHONUNBUFFERED=1``, ``TAGVIO_ZENOH_CONNECT`` set to the router
   and ``TAGVIO_ZENOH_CONFIG`` set to the entry's Zenoh profile if it has one;
3. prefixes each child's output lines with its name (``camera   | ...``);
4. subscribes to ``tagvio/<v>/health/*`` and reports when each service's first Health
   arrives (and any ``failed`` state);
5. restarts a service that died (non-zero exit or a signal) after a backoff that doubles
   from ``backoff_s`` to ``backoff_max_s`` and resets once it has run ``stable_s``; a
   service that fails the same way (exit code and last output line) within ``stable_s`` of
   each of ``crash_loop_tries`` starts in a row is in a crash loop: it is not restarted
   again, one line says why, the rest of the stack runs on and ``tagvio up`` exits 1;
6. stops when the ``until`` condition holds (``exit: SERVICE``: that service exited 0;
   ``setpoint_phase: done``: the vehicle's Setpoint reports that phase for ``hold_s``), after
   ``timeout_s``, or on SIGINT/SIGTERM: the signal is forwarded to every service (router last),
   each gets ``stop_timeout_s`` to exit, then its process group is killed. A second Ctrl-C
   kills at once. Exit code 0 on a requested stop or a met ``until``, 1 if a service kept
   failing (``max_restarts``) or the timeout passed first. If ``tagvio up`` itself is killed
   (SIGKILL, a crash), the kernel kills its children (Linux PR_SET_PDEATHSIG): no orphans.

``--out DIR`` (``${out}``) is created before any service starts, when the stack uses it.

A service whose module does not exist yet (``services/<name>/service.py``) is skipped with
a message (``optional: false`` entries make that an error).

Stack file (every key but ``services`` optional)::

    tagvio_stack: 1
    description: one line
    vehicle: uav0
    router: {listen: tcp/127.0.0.1:7447, config: null}   # null/absent: this machine has none
    monitor: {zenoh: null}          # Zenoh profile of tagvio up's own Health subscription
    defaults: {restart: on-failure, backoff_s: 0.5, backoff_max_s: 10, stable_s: 10,
               stop_timeout_s: 5, max_restarts: 20, crash_loop_tries: 3}
    services:
      camera:                       # the instance name (log prefix)
        service: camera             # default: the instance name
        args: [--config, configs/...]   # ${vehicle} ${router} ${out} ${repo} ${certs} expand
        vehicle: true               # pass --vehicle (true: the stack's; a string: that one)
        zenoh: ${certs}/zenoh/drone.json5   # TAGVIO_ZENOH_CONFIG for this service
        env: {KEY: value}
        restart: on-failure         # always | on-failure | never
        optional: true
        cpus: [0]                   # pin to these cores (sched_setaffinity, like taskset)
    until: {exit: offboard}         # or {setpoint_phase: done, hold_s: 1}
    timeout_s: 300
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Literal

from tagvio.config import read_yaml
from tagvio.errors import ConfigError

__all__ = ["GroupSpec", "ServiceSpec", "Stack", "Supervisor", "build_argv", "load_stack", "main", "processes"]

REPO = Path(__file__).resolve().parent.parent
STACK_DIR = REPO / "configs" / "stack"
PROFILES = ("sim", "onboard", "ground")
Restart = Literal["always", "on-failure", "never"]
_VAR = re.compile(r"\$\{([a-z_]+)\}")


# -- the stack file ----------------------------------------------------------------------


@dataclass(frozen=True)
class ServiceSpec:
    """One supervised process of a stack."""

    name: str
    service: str
    args: tuple[str, ...] = ()
    vehicle: str | None = None
    zenoh: str | None = None
    env: Mapping[str, str] = field(default_factory=dict)
    restart: Restart = "on-failure"
    optional: bool = True
    backoff_s: float = 0.5
    backoff_max_s: float = 10.0
    stable_s: float = 10.0
    stop_timeout_s: float = 5.0
    max_restarts: int = 20
    crash_loop_tries: int = 3  # the same quick failure this many starts in a row: stop restarting
    command: tuple[str, ...] = ()  # a raw argv instead of ``tagvio run`` (tests, tools)
    after: tuple[str, ...] = ()  # start only once each of these services reports Health
    members: tuple[str, ...] = ()  # a group (service "group"): its members' names
    member_services: tuple[str, ...] = ()  # ... and their services
    cpus: frozenset[int] = frozenset()  # pin the process to these cores (empty: wherever the OS likes)


@dataclass(frozen=True)
class Stack:
    """A parsed stack file with its variables expanded."""

    path: Path | None
    description: str
    vehicle: str
    router_listen: str | None
    router_config: str | None
    monitor_zenoh: str | None
    services: tuple[ServiceSpec, ...]
    until_exit: str | None = None
    until_phase: str | None = None
    until_hold_s: float = 1.0
    until_linger_s: float = 0.0  # keep running this long after the until condition (landing)
    timeout_s: float | None = None
    out: str | None = None  # ${out}, when the stack file uses it (created before the start)
    groups: tuple[GroupSpec, ...] = ()  # resolved into processes by processes(stack)

    @classmethod
    def of(
        cls, description: str, services: Sequence[ServiceSpec] = (), *, router_listen: str | None = None
    ) -> Stack:
        """A stack built in code (benches, tests) rather than read from a file: vehicle uav0."""
        return cls(
            path=None,
            description=description,
            vehicle="uav0",
            router_listen=router_listen,
            router_config=None,
            monitor_zenoh=None,
            services=tuple(services),
        )


@dataclass(frozen=True)
class GroupSpec:
    """Services of a stack that run in one process (``groups:``; configs/stack/README.md)."""

    name: str
    members: tuple[str, ...]
    delivery: Literal["direct", "zenoh"] = "direct"
    restart: Restart = "on-failure"
    timing: Mapping[str, Any] = field(default_factory=dict)  # backoff_s, ..., as in ServiceSpec


def _expand(value: str, variables: Mapping[str, str], where: str) -> str:
    def sub(m: re.Match[str]) -> str:
        name = m.group(1)
        if name not in variables:
            raise ConfigError(f"{where}: unknown variable ${{{name}}}; known: {', '.join(sorted(variables))}")
        return variables[name]

    return _VAR.sub(sub, value)


def _num(doc: Mapping[str, Any], key: str, default: float, where: str) -> float:
    v = doc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or v < 0:
        raise ConfigError(f"{where}.{key}: expected a non-negative number, got {v!r}")
    return float(v)


_STACK_KEYS = {
    "tagvio_stack",
    "description",
    "vehicle",
    "router",
    "monitor",
    "defaults",
    "services",
    "groups",
    "until",
    "timeout_s",
}
_TIMING_KEYS = {
    "backoff_s",
    "backoff_max_s",
    "stable_s",
    "stop_timeout_s",
    "max_restarts",
    "crash_loop_tries",
}  # restart/stop timing, for services and groups alike (_timing)
_SERVICE_KEYS = {
    "cpus",
    "service",
    "args",
    "vehicle",
    "zenoh",
    "env",
    "restart",
    "optional",
    "command",
    "enabled",
    "after",
} | _TIMING_KEYS
_GROUP_KEYS = {
    "services",
    "delivery",
    "restart",
} | _TIMING_KEYS


def load_stack(
    path: str | Path,
    *,
    vehicle: str | None = None,
    router: str | None = None,
    out: str | None = None,
    certs: str | None = None,
    overrides: Sequence[str] = (),
) -> Stack:
    """Read a stack file.

    Args:
        path: the YAML stack file.
        vehicle: replaces the stack's ``vehicle`` (``--vehicle``).
        router: replaces the router endpoint (``--router``): where the router listens and
            where every service connects.
        out: value of ``${out}`` (output directory for recordings); default ``runs/<stack>-<vehicle>``.
        certs: value of ``${certs}`` (a ``tagvio certs`` bundle); default ``certs``.
        overrides: ``SERVICE.key=value`` items, passed to that service as ``--set key=value``.

    Returns:
        The stack with every ``${var}`` expanded; each group is one ServiceSpec (``service:
        group``) in place of its first member, the members in its ``members``.

    Raises:
        ConfigError: naming the file and key of anything wrong.
    """
    p = Path(path)
    doc = read_yaml(p, "stack file")
    if not isinstance(doc.get("services"), dict):
        raise ConfigError(f"{p}: a stack file is a mapping with a 'services' mapping")
    unknown = set(doc) - _STACK_KEYS
    if unknown:
        raise ConfigError(f"{p}: unknown keys {sorted(unknown)}")
    veh = vehicle or str(doc.get("vehicle") or "uav0")
    rdoc = doc.get("router") or {}
    if not isinstance(rdoc, dict):
        raise ConfigError(f"{p}: router: expected a mapping (listen, config) or null")
    router_listen = router or rdoc.get("listen")
    connect = router or rdoc.get("connect") or router_listen or "tcp/127.0.0.1:7447"
    variables = {
        "vehicle": veh,
        "router": str(connect),
        "out": out or str(REPO / "runs" / f"{p.stem}-{veh}"),
        "repo": str(REPO),
        "certs": certs or "certs",
    }
    where = str(p)
    router_config = (
        _expand(str(rdoc["config"]), variables, f"{where}: router.config") if rdoc.get("config") else None
    )
    mdoc = doc.get("monitor") or {}
    monitor = _expand(str(mdoc["zenoh"]), variables, f"{where}: monitor.zenoh") if mdoc.get("zenoh") else None
    specs = _service_specs(doc, veh, variables, overrides, where)
    groups = _parse_groups(doc.get("groups") or {}, set(doc["services"]), doc.get("defaults") or {}, where)
    timeout = doc.get("timeout_s")
    stack = Stack(
        path=p,
        description=str(doc.get("description", "")),
        vehicle=veh,
        router_listen=str(router_listen) if router_listen else None,
        router_config=router_config,
        monitor_zenoh=monitor,
        services=tuple(specs),
        timeout_s=_num(doc, "timeout_s", 0, where) if timeout is not None else None,
        out=variables["out"] if "${out}" in p.read_text() else None,
        groups=groups,
    )
    udoc = _until(doc.get("until") or {}, processes(stack), where)  # processes() checks the groups
    return replace(
        stack,
        until_exit=udoc.get("exit"),
        until_phase=udoc.get("setpoint_phase"),
        until_hold_s=_num(udoc, "hold_s", 1.0, f"{where}: until"),
        until_linger_s=_num(udoc, "linger_s", 0.0, f"{where}: until"),
    )


def _service_specs(
    doc: Mapping[str, Any], veh: str, variables: Mapping[str, str], overrides: Sequence[str], where: str
) -> list[ServiceSpec]:
    """The enabled ``services`` entries, with the ``--set SERVICE.key=value`` overrides added."""
    defaults = doc.get("defaults") or {}
    sets: dict[str, list[str]] = {}
    for item in overrides:
        name, dot, kv = item.partition(".")
        if not dot or "=" not in kv:
            raise ConfigError(f"--set {item!r}: expected SERVICE.key=value (e.g. camera.rate_hz=10)")
        sets.setdefault(name, []).append(kv)
    specs = []
    for name, sdoc in doc["services"].items():
        spec = _service_spec(str(name), sdoc, defaults, veh, variables, sets.pop(str(name), []), where)
        if spec is not None:
            specs.append(spec)
    if sets:
        raise ConfigError(
            f"--set: no service named {sorted(sets)} in {where}; services: {[s.name for s in specs]}"
        )
    names = {s.name for s in specs}
    for spec in specs:
        if set(spec.after) - names:
            raise ConfigError(
                f"{where}: services.{spec.name}.after: no service named {sorted(set(spec.after) - names)}"
            )
    return specs


def _service_spec(
    name: str,
    sdoc: Any,
    defaults: Mapping[str, Any],
    veh: str,
    variables: Mapping[str, str],
    sets: list[str],
    where: str,
) -> ServiceSpec | None:
    """One ``services`` entry (None when ``enabled: false``)."""
    w = f"{where}: services.{name}"
    if sdoc is None:
        sdoc = {}
    if not isinstance(sdoc, dict):
        raise ConfigError(f"{w}: expected a mapping")
    bad = set(sdoc) - _SERVICE_KEYS
    if bad:
        raise ConfigError(f"{w}: unknown keys {sorted(bad)}")
    if sdoc.get("enabled", True) is False:
        return None
    args = sdoc.get("args") or []
    if not isinstance(args, list):
        raise ConfigError(f"{w}.args: expected a list of strings")
    args = [_expand(str(a), variables, f"{w}.args") for a in args]
    for kv in sets:
        args += ["--set", kv]
    v = sdoc.get("vehicle", True)
    spec_vehicle = veh if v is True else (None if v is False or v is None else _expand(str(v), variables, w))
    restart = sdoc.get("restart", defaults.get("restart", "on-failure"))
    if restart not in ("always", "on-failure", "never"):
        raise ConfigError(f"{w}.restart: expected always, on-failure or never, got {restart!r}")
    merged = {**defaults, **sdoc}
    command = sdoc.get("command") or []
    env = {str(k): _expand(str(val), variables, f"{w}.env") for k, val in (sdoc.get("env") or {}).items()}
    return ServiceSpec(
        name=name,
        service=str(sdoc.get("service", name)),
        args=tuple(args),
        vehicle=spec_vehicle,
        zenoh=_expand(str(sdoc["zenoh"]), variables, f"{w}.zenoh") if sdoc.get("zenoh") else None,
        env=env,
        restart=restart,
        optional=bool(sdoc.get("optional", True)),
        command=tuple(_expand(str(c), variables, f"{w}.command") for c in command),
        after=tuple(str(a) for a in sdoc.get("after") or ()),
        cpus=_cpus(sdoc.get("cpus"), f"{w}.cpus"),
        **_timing(merged, w),
    )


def _cpus(value: Any, where: str) -> frozenset[int]:
    """A ``cpus`` entry: a list of core numbers this machine has (absent: not pinned)."""
    if value is None:
        return frozenset()
    n = os.cpu_count() or 1
    if not isinstance(value, list) or not value or not all(isinstance(c, int) and 0 <= c < n for c in value):
        raise ConfigError(f"{where}: expected a list of core numbers 0..{n - 1}, got {value!r}")
    return frozenset(value)


def _timing(doc: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The restart/stop timing keys of a service or group entry."""
    return {
        "backoff_s": _num(doc, "backoff_s", 0.5, where),
        "backoff_max_s": _num(doc, "backoff_max_s", 10.0, where),
        "stable_s": _num(doc, "stable_s", 10.0, where),
        "stop_timeout_s": _num(doc, "stop_timeout_s", 5.0, where),
        "max_restarts": int(_num(doc, "max_restarts", 20, where)),
        "crash_loop_tries": int(_num(doc, "crash_loop_tries", 3, where)),
    }


def _parse_groups(
    groups: Any, declared: set[str], defaults: Mapping[str, Any], where: str
) -> tuple[GroupSpec, ...]:
    """The ``groups`` of a stack file (their members are checked by ``processes``).

    ``NAME: [service, ...]`` or ``NAME: {services: [...], delivery: direct|zenoh, restart,
    backoff_s, ...}``; the timing keys default to ``defaults``.
    """
    if not isinstance(groups, dict):
        raise ConfigError(f"{where}: groups: expected a mapping NAME: [service, ...]")
    out: list[GroupSpec] = []
    seen: dict[str, str] = {}
    for gname, gdoc in groups.items():
        w = f"{where}: groups.{gname}"
        gdoc = {"services": gdoc} if isinstance(gdoc, list) else gdoc
        if (
            not isinstance(gdoc, dict)
            or not isinstance(gdoc.get("services"), list)
            or set(gdoc) - _GROUP_KEYS
        ):
            raise ConfigError(f"{w}: expected [service, ...] or {{services: [...], delivery: direct|zenoh}}")
        for m in gdoc["services"]:
            if not isinstance(m, str) or m not in declared:
                raise ConfigError(f"{w}: no service named {m!r} in services")
            if m in seen:
                raise ConfigError(f"{w}: {m} is already in group {seen[m]}")
            seen[m] = str(gname)
        if gname in declared:
            raise ConfigError(f"{w}: a group cannot have the name of a service")
        delivery = gdoc.get("delivery", "direct")
        if delivery not in ("direct", "zenoh"):
            raise ConfigError(f"{w}.delivery: expected direct or zenoh, got {delivery!r}")
        merged = {**defaults, **gdoc}
        restart = merged.get("restart", "on-failure")
        if restart not in ("always", "on-failure", "never"):
            raise ConfigError(f"{w}.restart: expected always, on-failure or never, got {restart!r}")
        out.append(GroupSpec(str(gname), tuple(gdoc["services"]), delivery, restart, _timing(merged, w)))
    return tuple(out)


def processes(stack: Stack) -> tuple[ServiceSpec, ...]:
    """The processes of a stack: its services, each group as one ``tagvio run group`` spec.

    The group takes the place of its first member; its members' args are taken as they are
    now, so overrides applied to ``stack.services`` (demo, experiments) reach them. A member
    that is disabled is left out, a group left empty is dropped. ConfigError if members
    cannot share a process (a raw command, different Zenoh profiles or env).
    """
    by_name = {s.name: s for s in stack.services}
    first: dict[str, ServiceSpec] = {}
    grouped: set[str] = set()
    for g in stack.groups:
        members = [by_name[m] for m in g.members if m in by_name]
        if not members:
            continue
        _check_members(g, members)
        first[members[0].name] = _group_spec(g, members)
        grouped |= {m.name for m in members}
    return tuple(first.get(s.name, s) for s in stack.services if s.name in first or s.name not in grouped)


def _check_members(g: GroupSpec, members: list[ServiceSpec]) -> None:
    w = f"groups.{g.name}"
    for m in members:
        if m.command or m.service in ("router", "group"):
            raise ConfigError(f"{w}: {m.name} runs a command, not a service: it cannot join a group")
    if len({(m.zenoh, tuple(sorted(m.env.items()))) for m in members}) > 1:
        raise ConfigError(f"{w}: members share one process: give them the same zenoh profile and env")


def _group_spec(g: GroupSpec, members: list[ServiceSpec]) -> ServiceSpec:
    args: list[str] = ["--delivery", g.delivery]
    for m in members:
        args += ["--", *member_argv(m)]
    return ServiceSpec(
        name=g.name,
        service="group",
        args=tuple(args),
        vehicle=None,
        zenoh=members[0].zenoh,
        env=members[0].env,
        restart=g.restart,
        optional=all(m.optional for m in members),
        members=tuple(m.name for m in members),
        member_services=tuple(m.service for m in members),
        after=tuple(sorted({a for m in members for a in m.after} - {m.name for m in members})),
        cpus=frozenset().union(*(m.cpus for m in members)),
        **g.timing,
    )


def _until(udoc: Any, specs: Sequence[ServiceSpec], where: str) -> Mapping[str, Any]:
    if not isinstance(udoc, dict) or set(udoc) - {"exit", "setpoint_phase", "hold_s", "linger_s"}:
        raise ConfigError(
            f"{where}: until: expected {{exit: SERVICE}} or {{setpoint_phase: PHASE, hold_s: S}}"
            " (and optionally linger_s: S)"
        )
    if udoc.get("exit") and udoc["exit"] not in [s.name for s in specs]:
        inside = [s.name for s in specs if udoc["exit"] in s.members]
        why = f" (it is in group {inside[0]}: a group ends when all its members have)" if inside else ""
        raise ConfigError(f"{where}: until.exit: no service named {udoc['exit']!r}{why}")
    return udoc


def member_argv(spec: ServiceSpec) -> list[str]:
    """``SERVICE ARGS [--vehicle V]``: a service's part of ``tagvio run`` (alone or in a group)."""
    argv = [spec.service, *spec.args]
    if spec.vehicle is not None and spec.service not in ("router", "group"):
        argv += ["--vehicle", spec.vehicle]
    return argv


def build_argv(spec: ServiceSpec, python: str = sys.executable) -> list[str]:
    """The command line of one service: ``python -m apps.cli run SERVICE ARGS [--vehicle V]``."""
    if spec.command:
        return list(spec.command)
    return [python, "-m", "apps.cli", "run", *member_argv(spec)]


def router_spec(stack: Stack) -> ServiceSpec | None:
    """The router of a stack as a service (None when this machine hosts no router)."""
    if not stack.router_listen:
        return None
    args: list[str] = ["--listen", stack.router_listen]
    if stack.router_config:
        args += ["--config", stack.router_config]
    return ServiceSpec(name="router", service="router", args=tuple(args), restart="always", optional=False)


def service_exists(service: str) -> bool:
    """True if ``tagvio run SERVICE`` has a module to run (router is built in)."""
    if service in ("router", "group"):
        return True
    # by file, not by import: the children run from the repo, whatever this process's sys.path
    return (REPO / "services" / service / "service.py").is_file()


def _endpoint_addr(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/tls/quic endpoint, None for anything else."""
    m = re.match(r"^(tcp|tls|quic)/(\[?[^\]]+\]?|[^:]+):(\d+)", endpoint)
    if not m:
        return None
    host = m.group(2).strip("[]")
    return ("127.0.0.1" if host in ("0.0.0.0", "localhost") else host, int(m.group(3)))


def port_open(endpoint: str, timeout: float = 0.2) -> bool:
    """True if something accepts TCP connections at the endpoint's address."""
    addr = _endpoint_addr(endpoint)
    if addr is None:
        return False
    try:
        with socket.create_connection(addr, timeout=timeout):
            return True
    except OSError:
        return False


# -- supervision --------------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1
try:
    _LIBC: Any = ctypes.CDLL(None, use_errno=True)
except OSError:  # not Linux/glibc: children are still stopped by process group
    _LIBC = None


def _child_setup(sig: int, cpus: frozenset[int]) -> Callable[[], None]:
    """A preexec_fn: ``sig`` when the supervisor dies (even by SIGKILL, Linux); pinned to ``cpus``.

    Pinning is what ``taskset`` does; an empty set leaves the child where the OS puts it.
    """

    def setup() -> None:  # runs in the child between fork and exec: two syscalls, no Python state
        if _LIBC is not None:
            _LIBC.prctl(_PR_SET_PDEATHSIG, sig)
        if cpus:
            os.sched_setaffinity(0, cpus)

    return setup


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


@dataclass
class _Child:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    failures: int = 0  # consecutive quick failures (backoff exponent)
    next_start: float | None = 0.0
    last_exit: int | None = None
    done: bool = False
    first_health: float | None = None
    health_state: str | None = None
    reader: threading.Thread | None = None
    held: bool = False  # killed on purpose (a fault): not restarted until restart()
    members_seen: set[str] = field(default_factory=set)  # members whose Health came since...
    members_since: float | None = None  # ... this start
    last_line: str = ""  # the last non-empty output line of the current run
    failure: tuple[int, str] | None = (
        None  # (exit code, last line with digits masked) of the last quick failure
    )
    same_failures: int = 0  # consecutive quick failures with that signature


_STAMP = re.compile(r"^\d{4}-\d\d-\d\d[ T][\d:,.]+\s*")


def _signature(code: int, line: str) -> tuple[int, str]:
    """What makes two failures "the same way": exit code and last line, stamps and numbers masked."""
    return code, re.sub(r"\d+", "#", _STAMP.sub("", line))


def _health_of(spec: ServiceSpec, source: str, service: str) -> str | None:
    """Which service of ``spec`` a Health from (source, service) is about (None: not spec's).

    A plain service: its own name. A group: the member whose name or service matches, so
    that each member's first Health is reported and the group counts as up once all have.
    """
    if not spec.members:
        if spec.name in (source, service) or spec.service in (source, service):
            return spec.name
        return None
    pairs = list(zip(spec.members, spec.member_services, strict=True))
    for name, svc in pairs:  # an instance name first: two estimators share a service name
        if source in (name, svc):
            return name
    for name, svc in pairs:
        if service in (name, svc):
            return name
    return None


class Supervisor:
    """Runs one Stack: start, prefix logs, watch Health, restart with backoff, stop cleanly."""

    def __init__(
        self,
        stack: Stack,
        *,
        out: IO[str] | None = None,
        env: Mapping[str, str] | None = None,
        python: str = sys.executable,
        health: bool = True,
        color: bool | None = None,
        log_dir: Path | None = None,
        on_start: Callable[[str], None] | None = None,
    ) -> None:
        """Supervise ``stack``.

        ``log_dir`` puts each child's output in ``<name>.log`` there instead of the prefixed
        stream; ``on_start(name)`` is called after each (re)start of a service.
        """
        self.stack = stack
        self.log_dir = log_dir
        self.on_start = on_start
        self.out = out or sys.stdout
        self.python = python
        self.health_enabled = health
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._force = False
        self._stop_reason = ""
        self._signal: int | None = None
        self._t0 = time.monotonic()
        self.missing: list[str] = []
        self.exit_codes: dict[str, int] = {}
        self.crash_looped: list[str] = []  # services stopped in a crash loop (tagvio up exits 1)
        base = dict(os.environ if env is None else env)
        base["PYTHONUNBUFFERED"] = "1"
        connect = self._connect_endpoint()
        if connect:
            base["TAGVIO_ZENOH_CONNECT"] = connect
        self.base_env = base
        self.children: list[_Child] = []
        self.router: _Child | None = None
        r = router_spec(stack)
        if r is not None:
            self.router = _Child(r)
        for s in processes(stack):
            if not s.command and not service_exists(s.service):
                if not s.optional:
                    raise ConfigError(
                        f"{s.name}: service {s.service!r} is not built yet (services/{s.service}/)"
                    )
                self.missing.append(s.name)
                continue
            self.children.append(_Child(s))
        names = [c.spec.name for c in self.children] + ["router", "up"]
        self._width = max(len(n) for n in names)
        self._color = self.out.isatty() if color is None else color
        self._phase_since: float | None = None
        self.until_met = False
        self._stop_at: float | None = None
        self.health_seen: dict[str, float] = {}

    def _connect_endpoint(self) -> str | None:
        if self.stack.router_listen:
            listen = self.stack.router_listen
            addr = _endpoint_addr(listen)
            if addr and listen.split("/", 1)[1].startswith("0.0.0.0"):
                return f"{listen.split('/', 1)[0]}/127.0.0.1:{addr[1]}"
            return listen
        return None

    # -- output -----------------------------------------------------------------------------

    def say(self, text: str, name: str = "up") -> None:
        """Print one line with a name prefix (thread-safe)."""
        prefix = f"{name:<{self._width}} | "
        if self._color:
            colour = 30 + 1 + (sum(map(ord, name)) % 6)
            prefix = f"\x1b[{colour}m{prefix}\x1b[0m"
        with self._lock:
            self.out.write(prefix + text + "\n")
            self.out.flush()

    def _pump(self, child: _Child, stream: IO[bytes]) -> None:
        f = open(self.log_dir / f"{child.spec.name}.log", "ab") if self.log_dir is not None else None  # noqa: SIM115
        try:
            for raw in iter(stream.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                if line.strip():
                    child.last_line = line.strip()
                if f is not None:
                    f.write(raw)
                    f.flush()
                else:
                    self.say(line, child.spec.name)
        finally:
            if f is not None:
                f.close()
            stream.close()

    # -- processes ----------------------------------------------------------------------------

    def _start(self, child: _Child) -> None:
        spec = child.spec
        env = {**self.base_env, **spec.env}
        if spec.zenoh:
            env["TAGVIO_ZENOH_CONFIG"] = spec.zenoh
        argv = build_argv(spec, self.python)
        child.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            process_group=0,
            # if tagvio up itself dies (SIGKILL, crash) nothing may survive it: SIGKILL, because a
            # graceful exit could wait on a router that is going away at the same moment (seen in
            # tests); the normal stop path (Ctrl-C, SIGTERM, until) is the graceful one
            preexec_fn=_child_setup(signal.SIGKILL, spec.cpus),
        )
        child.started_at = time.monotonic()
        child.next_start = None
        child.last_line = ""
        assert child.proc.stdout is not None
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc.stdout), daemon=True)
        child.reader.start()
        what = "started" if child.restarts == 0 else f"restarted (#{child.restarts})"
        self.say(f"{spec.name} {what}: pid {child.proc.pid}")
        if self.on_start is not None:
            self.on_start(spec.name)

    def _child(self, name: str) -> _Child:
        for c in self.children:
            if c.spec.name == name:
                return c
        for c in self.children:
            if name in c.spec.members:
                raise KeyError(f"{name!r} runs in group {c.spec.name!r}: kill or restart the group")
        raise KeyError(f"no service named {name!r} in this stack")

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Signal service ``name`` (a fault: SIGKILL by default); it stays down until :meth:`restart`."""
        c = self._child(name)
        c.held = True
        proc = c.proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
            proc.wait()

    def add(self, spec: ServiceSpec) -> None:
        """Start one more service while the stack runs (at the main loop's next turn)."""
        if any(c.spec.name == spec.name for c in self.children):
            raise ConfigError(f"a service named {spec.name!r} runs already")
        self.exit_codes.pop(spec.name, None)  # a service of that name that ran before
        self.children.append(_Child(spec))

    def remove(self, name: str, timeout_s: float | None = None) -> int | None:
        """Stop service ``name`` (SIGTERM, SIGKILL after its stop_timeout_s) and forget it; its exit code."""
        c = self._child(name)
        c.held = True
        proc = c.proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=c.spec.stop_timeout_s if timeout_s is None else timeout_s)
            except subprocess.TimeoutExpired:
                self.say(f"{name} did not stop: killing it")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        if c.reader is not None:
            c.reader.join(timeout=5.0)
        self.children.remove(c)
        return None if proc is None else proc.returncode

    def pid(self, name: str) -> int | None:
        """The process id of a running service (``router`` for the router), None when it is not running."""
        c = self.router if name == "router" else self._child(name)
        proc = None if c is None else c.proc
        return proc.pid if proc is not None and proc.poll() is None else None

    def restart(self, name: str) -> None:
        """Start a service that :meth:`kill` stopped again, at the main loop's next turn."""
        c = self._child(name)
        c.held, c.done = False, False
        c.restarts += 1
        c.next_start = time.monotonic()

    def _waiting_for(self, child: _Child) -> bool:
        """True while a service of ``child.spec.after`` has not reported Health yet."""
        if not child.spec.after or child.restarts or child.started_at or not self.health_enabled:
            return False
        healthy = {c.spec.name for c in self.children if c.first_health is not None}
        healthy |= {m for c in self.children for m in c.members_seen}  # members of groups
        return not set(child.spec.after) <= healthy

    def _on_exit(self, child: _Child, code: int, now: float) -> None:
        spec = child.spec
        child.last_exit = code
        self.exit_codes[spec.name] = code
        child.proc = None
        if child.held:
            self.say(f"{spec.name} {_describe_exit(code)} (on purpose); held until restarted")
            child.next_start = None
            return
        if self.stack.until_exit == spec.name and code == 0:
            self.say(f"{spec.name} finished (exit code 0): until condition met")
            child.done = True
            self.until_reached()
            return
        failed = code != 0
        if spec.restart == "never" or (spec.restart == "on-failure" and not failed):
            self.say(f"{spec.name} ended ({_describe_exit(code)}); not restarted (restart: {spec.restart})")
            child.done = True
            return
        ran = now - child.started_at
        child.failures = 0 if ran >= spec.stable_s else child.failures + 1
        if self._crash_loop(child, code, ran):
            return
        if child.restarts >= spec.max_restarts:
            self.say(f"{spec.name} {_describe_exit(code)}; gave up after {child.restarts} restarts")
            child.done = True
            self._stop_reason = f"{spec.name} kept failing"
            self.request_stop(self._stop_reason, failure=True)
            return
        delay = min(spec.backoff_max_s, spec.backoff_s * (2 ** max(0, child.failures - 1)))
        child.next_start = now + delay
        child.restarts += 1
        what = _describe_exit(code)
        self.say(f"{spec.name} {what} after {ran:.1f} s; restart #{child.restarts} in {delay:.1f} s")

    def _crash_loop(self, child: _Child, code: int, ran: float) -> bool:
        """Count a failure; True (and the one line that says why) once it is a crash loop."""
        spec = child.spec
        if ran >= spec.stable_s:
            child.failure, child.same_failures = None, 0
            return False
        sig = _signature(code, child.last_line)
        child.same_failures = child.same_failures + 1 if sig == child.failure else 1
        child.failure = sig
        if spec.crash_loop_tries <= 0 or child.same_failures < spec.crash_loop_tries:
            return False
        last = f": {child.last_line}" if child.last_line else ""
        self.say(
            f"{spec.name} crash loop: {_describe_exit(code)} within {spec.stable_s:.0f} s of each of its last "
            f"{child.same_failures} starts, the same way each time{last}; not restarted again (fix the cause)"
        )
        child.done = True
        self.crash_looped.append(spec.name)
        return True

    def _crash_loop_failure(self) -> bool:
        """A crash loop makes the run a failure (exit 1) even after a requested stop."""
        if self.crash_looped:
            self._failure = True
            self._stop_reason = f"{', '.join(self.crash_looped)} stopped in a crash loop"
        return bool(self.crash_looped)

    def _terminate(self, children: Sequence[_Child], sig: int) -> None:
        live = [c for c in children if c.proc is not None and c.proc.poll() is None]
        for c in live:
            assert c.proc is not None
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.proc.pid, sig)
        timeout = max((c.spec.stop_timeout_s for c in live), default=0.0)
        deadline = time.monotonic() + timeout
        for c in live:
            assert c.proc is not None
            while c.proc.poll() is None and time.monotonic() < deadline and not self._force:
                time.sleep(0.02)
            if c.proc.poll() is None:
                self.say(f"{c.spec.name} did not stop in {timeout:.0f} s: killing it")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
                c.proc.wait()
            code = c.proc.returncode
            self.exit_codes[c.spec.name] = code
            self.say(f"{c.spec.name} stopped ({_describe_exit(code)})")
            # make sure nothing of its group survives (grandchildren)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.proc.pid, signal.SIGKILL)
            if c.reader is not None:
                c.reader.join(timeout=5.0)
            c.proc = None

    # -- stop requests ---------------------------------------------------------------------------

    def until_reached(self) -> None:
        """The until condition holds: stop now, or after ``until.linger_s`` (the vehicle lands meanwhile)."""
        self.until_met = True
        linger = self.stack.until_linger_s
        if linger > 0.0:
            self.say(f"stopping in {linger:.1f} s (until.linger_s)")
            self._stop_at = time.monotonic() + linger
        else:
            self.request_stop("until condition met")

    def request_stop(self, reason: str, *, failure: bool = False) -> None:
        """Ask the main loop to stop everything."""
        if not self._stop.is_set():
            self._stop_reason = reason
            self._failure = failure
        self._stop.set()

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self._stop.is_set():
            self._force = True
            return
        self._signal = signum
        self.request_stop(f"{signal.Signals(signum).name} received")

    # -- health ------------------------------------------------------------------------------------

    def _open_monitor(self) -> Any:
        try:
            from tagvio import keys
            from tagvio.bus import Bus, BusProfile

            prof = BusProfile.from_env(self.base_env)
            if self.stack.monitor_zenoh:
                prof = BusProfile(config_file=self.stack.monitor_zenoh)
            bus = Bus("up", profile=prof, vehicle=self.stack.vehicle, instance="up")
            vehicles = sorted(
                {c.spec.vehicle or self.stack.vehicle for c in self.children} | {self.stack.vehicle}
            )
            for v in vehicles:
                bus.subscribe(keys.health(v, "*"), self._on_health, expect="tagvio.Health/1")
            if self.stack.until_phase:
                bus.subscribe(
                    keys.setpoint(self.stack.vehicle), self._on_setpoint, expect="tagvio.Setpoint/1"
                )
            return bus
        except Exception as err:  # the stack runs without the monitor; say why
            self.say(f"health monitor unavailable ({err}); supervising processes only")
            return None

    def _on_health(self, msg: dict[str, Any], key: str) -> None:
        v = key.split("/")[1]
        source, service, state = msg["source"], msg["service"], msg["state"]
        now = time.monotonic()
        for c in self.children:
            member = _health_of(c.spec, source, service)
            if (c.spec.vehicle or self.stack.vehicle) != v or member is None:
                continue
            if c.members_since != c.started_at:  # (re)started since: every member anew
                c.members_seen, c.members_since = set(), c.started_at
            if member not in c.members_seen:
                c.members_seen.add(member)
                who = c.spec.name if member == c.spec.name else f"{c.spec.name}/{member}"
                self.say(f"{who} reports Health ({state}) {now - c.started_at:.1f} s after start")
                if len(c.members_seen) >= max(1, len(c.spec.members)):
                    c.first_health = now
            if state == "failed" and c.health_state != "failed":
                self.say(f"{c.spec.name} reports state failed: {msg.get('message', '')}")
            c.health_state = state
            break
        self.health_seen[f"{v}/{source}"] = now

    def _on_setpoint(self, msg: dict[str, Any], _key: str) -> None:
        if msg.get("phase") == self.stack.until_phase:
            if self._phase_since is None:
                self._phase_since = time.monotonic()
            elif time.monotonic() - self._phase_since >= self.stack.until_hold_s and not self.until_met:
                self.say(f"setpoint phase {self.stack.until_phase!r}: until condition met")
                self.until_reached()
        else:
            self._phase_since = None

    # -- main loop ---------------------------------------------------------------------------------

    def _start_router(self) -> None:
        """Start the stack's router and wait for its port (or use one already listening there)."""
        if self.router is None:
            return
        listen = self.router.spec.args[1]
        if port_open(listen):
            self.say(f"a router is already listening at {listen}; using it")
            self.router = None
            return
        self._start(self.router)
        deadline = time.monotonic() + 15.0
        while not port_open(listen) and time.monotonic() < deadline and not self._stop.is_set():
            if self.router.proc is not None and self.router.proc.poll() is not None:
                raise ConfigError(
                    f"the router exited at start ({_describe_exit(self.router.proc.returncode)})"
                )
            time.sleep(0.05)
        if not self._stop.is_set():
            self.say(f"router ready at {listen}")

    def run(self, *, install_signals: bool = True) -> int:
        """Run until the until-condition, a timeout, a signal or a permanent failure; the exit code."""
        self._failure = False
        if install_signals:
            old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        monitor = None
        all_healthy_said = False
        try:
            title = self.stack.path.name if self.stack.path else "stack"
            self.say(f"stack {title}: {self.stack.description}".rstrip(": "))
            for name in self.missing:
                self.say(f"{name}: not built yet in this version; skipped")
            self._start_router()
            if self.health_enabled and not self._stop.is_set():
                monitor = self._open_monitor()
            for c in self.children:
                if self._stop.is_set():
                    break
                if not c.spec.after:
                    self._start(c)
            while not self._stop.wait(0.05):
                now = time.monotonic()
                for c in [*([self.router] if self.router else []), *self.children]:
                    if c.proc is not None:
                        code = c.proc.poll()
                        if code is not None:
                            if c.reader is not None:
                                c.reader.join(timeout=5.0)
                            self._on_exit(c, code, now)
                    elif (
                        not c.done
                        and not c.held
                        and c.next_start is not None
                        and now >= c.next_start
                        and not self._stop.is_set()
                        and not self._waiting_for(c)
                    ):
                        self._start(c)
                if (
                    not all_healthy_said
                    and monitor is not None
                    and self.children
                    and all(c.first_health is not None for c in self.children if not c.done)
                ):
                    all_healthy_said = True
                    self.say(f"all {len(self.children)} services report Health ({now - self._t0:.1f} s)")
                if self.children and all(c.done for c in self.children) and not self._stop.is_set():
                    self.request_stop("every service ended")
                if self._stop_at is not None and now >= self._stop_at:
                    self.request_stop("until condition met")
                if self.stack.timeout_s and now - self._t0 > self.stack.timeout_s:
                    until = bool(self.stack.until_exit or self.stack.until_phase)
                    self.request_stop(f"timeout of {self.stack.timeout_s:.0f} s reached", failure=until)
        finally:
            self.say(f"stopping: {self._stop_reason or 'exiting'}")
            sig = signal.SIGTERM if self._signal == signal.SIGTERM else signal.SIGINT
            self._terminate(self.children, sig)
            if monitor is not None:
                try:
                    monitor.close()
                except Exception as err:  # the router may be gone already
                    self.say(f"monitor close: {err}")
            if self.router is not None:
                self._terminate([self.router], signal.SIGTERM)
            if install_signals:
                for s, h in old.items():
                    signal.signal(s, h)
        if self._failure or self._crash_loop_failure():
            self.say(f"stopped with an error: {self._stop_reason}")
            return 1
        self.say("all stopped")
        return 0


# -- CLI ----------------------------------------------------------------------------------------


def stack_path(profile: str | None, stack: str | None) -> Path:
    """The stack file for ``--stack`` or ``--profile`` (default: sim)."""
    if stack:
        return Path(stack)
    name = profile or "sim"
    if name not in PROFILES:
        raise ConfigError(f"--profile {name!r}: expected one of {', '.join(PROFILES)} (or --stack FILE)")
    return STACK_DIR / f"{name}.yaml"


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Command-line options of ``tagvio up``."""
    ap = argparse.ArgumentParser(
        prog="tagvio up", description="start a stack of tagvio services as processes"
    )
    ap.add_argument("--profile", choices=PROFILES, help="configs/stack/<profile>.yaml (default sim)")
    ap.add_argument("--stack", help="a stack file instead of a profile")
    ap.add_argument("--vehicle", help="vehicle namespace tagvio/<v>/... (default: the stack's, uav0)")
    ap.add_argument("--router", help="router endpoint to listen on / connect to (e.g. tcp/127.0.0.1:7447)")
    ap.add_argument("--certs", help="a `tagvio certs` bundle directory (${certs} in the stack)")
    ap.add_argument("--out", help="output directory (${out} in the stack; default runs/<stack>-<vehicle>)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="SERVICE.KEY=VALUE", help="override a service key"
    )
    ap.add_argument("--timeout", type=float, help="stop after this many seconds")
    ap.add_argument("--no-health", action="store_true", help="do not subscribe to Health")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    return ap.parse_args(list(argv))


def main(argv: Sequence[str], *, configure: Callable[[Stack], Stack] | None = None) -> int:
    """``tagvio up``: run a stack until its until-condition, a timeout or Ctrl-C."""
    a = parse_args(argv)
    # paths the user typed are relative to where they typed them; the children run in the repo
    absolute = {
        k: str(Path(getattr(a, k)).resolve()) if getattr(a, k) else None for k in ("stack", "out", "certs")
    }
    st = load_stack(
        stack_path(a.profile, absolute["stack"]),
        vehicle=a.vehicle,
        router=a.router,
        out=absolute["out"],
        certs=absolute["certs"],
        overrides=a.set,
    )
    if a.timeout is not None:
        st = replace(st, timeout_s=a.timeout)
    if configure is not None:
        st = configure(st)
    if a.dry_run:
        r = router_spec(st)
        for spec in [*([r] if r else []), *processes(st)]:
            flag = "" if spec.command or service_exists(spec.service) else "   # not built yet"
            zen = f"TAGVIO_ZENOH_CONFIG={spec.zenoh} " if spec.zenoh else ""
            print(f"{spec.name}: {zen}{' '.join(build_argv(spec, 'python'))}{flag}")
        return 0
    if st.out:
        try:
            Path(st.out).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--out {st.out}: cannot create the output directory: {err}") from err
    return Supervisor(st, health=not a.no_health).run()
