"""The message bus: typed publish/subscribe of tagvio messages over eclipse-zenoh.

Only services import this module (the core stays free of sessions). A Bus owns one
Zenoh session and a HealthStats; it encodes on publish, decodes and validates on receive,
counts every bad message (``bad_input`` and ``bad_input.<kind>``), logs it once per key
and kind, and never lets a callback exception kill the session thread.

Profiles (``BusProfile``): by default a peer that connects to a local router at
``tcp/127.0.0.1:7447`` with multicast scouting off, so nothing leaves loopback and
processes on one machine find each other as soon as ``tagvio up`` (or ``tagvio run
router``) is running; a peer keeps retrying while the router is down. ``client`` talks to
a remote router (drone <-> ground), ``router`` is the router itself; a Zenoh JSON5 file
(``configs/zenoh/*.json5``, TLS and credentials) may be given instead.
Env: TAGVIO_ZENOH_MODE, TAGVIO_ZENOH_CONNECT, TAGVIO_ZENOH_LISTEN, TAGVIO_ZENOH_CONFIG
(comma-separated endpoint lists), TAGVIO_ZENOH_SHM (0: frames are not put from shared memory).

Heavy publications (frames) are put from Zenoh shared memory (``shm_provider``): a
subscriber process on the same host maps them instead of reading them through a socket.

Several services in one process (a group, apps/group.py) share one session: each has its
own Bus (``Bus(..., session=shared)``: its own Health key and counters; closing it leaves the
session open). Between them a message goes one of two ways, the group's ``delivery``:

- ``zenoh``: Zenoh delivers a session's own publications to its own subscribers; the message
  is encoded, decoded and validated as between processes;
- ``direct``: a :class:`LocalHub` hands the message dict itself to the subscribers of the
  process (validated once, by the publisher, never encoded for them); Zenoh carries it only
  to subscribers in other processes, and the publisher encodes it only while one matches.
  A delivered dict is shared by every local subscriber: receivers read it, never change it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh

from tagvio import keys, wire
from tagvio.errors import ConfigError, WireError
from tagvio.health import HealthStats

log = logging.getLogger("tagvio.bus")

Mode = Literal["peer", "client", "router"]
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
Message = dict[str, Any]


@dataclass(frozen=True)
class KeyFilter:
    """Keys matched by any ``include`` key expression and by none of ``exclude``, as Zenoh matches.

    Matching is zenoh.KeyExpr's own (``includes``): ``*`` is one chunk, ``**`` any number of
    chunks (none included), ``$*`` part of a chunk; so what the recorder subscribes to and what
    it filters agree by construction. Expressions are canonicalised (``a/**/**`` -> ``a/**``);
    one that is not a key expression raises ConfigError naming it. A key that is not a valid
    key (a recording's damaged topic) matches nothing. Verdicts are memoised per key (a stack
    has a few dozen keys).
    """

    include: tuple[str, ...] = ("tagvio/**",)
    exclude: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "_inc", [self._expr(e) for e in self.include])
        object.__setattr__(self, "_exc", [self._expr(e) for e in self.exclude])
        object.__setattr__(self, "_memo", {})

    @staticmethod
    def _expr(expr: str) -> zenoh.KeyExpr:
        try:
            return zenoh.KeyExpr.autocanonize(expr)
        except zenoh.ZError as err:
            raise ConfigError(f"{expr!r} is not a Zenoh key expression: {err}") from err

    def __call__(self, key: str) -> bool:
        """True if ``key`` passes the filter."""
        memo: dict[str, bool] = self._memo  # type: ignore[attr-defined]
        ok = memo.get(key)
        if ok is None:
            ok = self._match(key)
            if len(memo) < 4096:
                memo[key] = ok
        return ok

    def _match(self, key: str) -> bool:
        try:
            k = zenoh.KeyExpr(key)
        except zenoh.ZError:
            return False
        inc: list[zenoh.KeyExpr] = self._inc  # type: ignore[attr-defined]
        exc: list[zenoh.KeyExpr] = self._exc  # type: ignore[attr-defined]
        return any(e.includes(k) for e in inc) and not any(e.includes(k) for e in exc)


@dataclass(frozen=True)
class BusProfile:
    """How to open the Zenoh session."""

    mode: Mode = "peer"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False
    shm: bool = True
    """Heavy publications (frames) from our shared-memory pool (SHM_MIN_BYTES); env TAGVIO_ZENOH_SHM=0:
    no shared memory at all (Zenoh 1.10 otherwise copies big payloads into a pool of its own)."""
    extra: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: Any) -> BusProfile:
        """Profile from TAGVIO_ZENOH_* variables, then explicit overrides."""
        e = os.environ if env is None else env
        kw: dict[str, Any] = {}
        if e.get("TAGVIO_ZENOH_MODE"):
            kw["mode"] = e["TAGVIO_ZENOH_MODE"]
        if e.get("TAGVIO_ZENOH_CONNECT") is not None and "TAGVIO_ZENOH_CONNECT" in e:
            kw["connect"] = tuple(x for x in e["TAGVIO_ZENOH_CONNECT"].split(",") if x)
        if e.get("TAGVIO_ZENOH_LISTEN"):
            kw["listen"] = tuple(x for x in e["TAGVIO_ZENOH_LISTEN"].split(",") if x)
        if e.get("TAGVIO_ZENOH_CONFIG"):
            kw["config_file"] = e["TAGVIO_ZENOH_CONFIG"]
        if e.get("TAGVIO_ZENOH_SHM"):
            kw["shm"] = e["TAGVIO_ZENOH_SHM"].lower() not in ("0", "false", "no", "off")
        kw.update({k: v for k, v in overrides.items() if v is not None})
        prof = cls(**kw)
        if prof.mode not in ("peer", "client", "router"):
            raise ConfigError(f"TAGVIO_ZENOH_MODE={prof.mode!r}: expected peer, client or router")
        return prof

    def to_config(self) -> zenoh.Config:
        """The zenoh.Config of this profile."""
        if self.config_file:
            try:
                return zenoh.Config.from_file(self.config_file)
            except Exception as err:  # zenoh raises ZError with the parser's message
                raise ConfigError(f"{self.config_file}: invalid Zenoh config: {err}") from err
        scouting: dict[str, Any] = {"multicast": {"enabled": self.multicast}}
        if self.mode == "peer":
            # Zenoh's default makes open() wait up to 500 ms for peers to scout; with multicast off
            # there are none to wait for, but about 1 open in 3 paid the 500 ms anyway (measured:
            # 40 opens against a local router), a restarted service's whole start-up budget.
            # Peers learnt later by gossip are connected in the background all the same.
            scouting["delay"] = 0
        doc: dict[str, Any] = {"mode": self.mode, "scouting": scouting}
        if not self.shm:  # no shared memory at all, not even Zenoh's own for big payloads
            doc["transport"] = {"shared_memory": {"enabled": False}}
        if self.connect and self.mode != "router":
            doc["connect"] = {"endpoints": list(self.connect)}
        if self.listen or self.mode == "router":
            doc["listen"] = {"endpoints": list(self.listen or (DEFAULT_ROUTER,))}
        doc.update(self.extra)
        return zenoh.Config.from_json5(json.dumps(doc))


SHM_MIN_BYTES = 64 * 1024
"""A heavy message at least this big goes out of shared memory (one copy into it, none on the way)."""
SHM_POOL_BYTES = 32 * 1024 * 1024
"""The process's shared-memory pool: ~90 720x480 mono8 frames in flight at most."""
_shm_lock = threading.Lock()
_shm_pool: list[Any] = []


def shm_provider() -> Any:
    """The process's Zenoh shared-memory provider (made on first use), or None where there is none.

    Zenoh (1.x) hands a shared-memory payload to a subscriber on the same host without a
    copy through the socket; to one elsewhere (or one with shared memory off) it copies it,
    so this changes nothing on the wire. Measured in bench/bench_shm.py.
    """
    with _shm_lock:
        if not _shm_pool:
            try:
                _shm_pool.append(zenoh.shm.ShmProvider.default_backend(SHM_POOL_BYTES))
            except Exception as err:  # no POSIX shared memory here (a container without /dev/shm)
                log.info("no Zenoh shared memory (%s): frames are copied", err)
                _shm_pool.append(None)
        return _shm_pool[0]


class _Once:
    """Log a message once per (key, kind) so a flood of bad input cannot flood the log."""

    def __init__(self) -> None:
        self._seen: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def first(self, key: str, kind: str) -> bool:
        with self._lock:
            if (key, kind) in self._seen:
                return False
            self._seen.add((key, kind))
            return True


class LocalHub:
    """Direct hand-over of message dicts between the Buses of one process (delivery ``direct``).

    Subscribers register a handler per key expression; ``deliver`` calls every handler whose
    expression intersects the published key, in the publisher's thread. The handlers matching
    a key are cached until the next (un)registration.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[tuple[zenoh.KeyExpr, Callable[[Message, str], None]]] = []
        self._cache: dict[str, list[Callable[[Message, str], None]]] = {}

    def add(self, key: str, handler: Callable[[Message, str], None]) -> _HubToken:
        """Register ``handler(msg, key)`` for messages on keys matching ``key``."""
        entry = (zenoh.KeyExpr(key), handler)
        with self._lock:
            self._subs.append(entry)
            self._cache.clear()
        return _HubToken(self, entry)

    def remove(self, entry: tuple[zenoh.KeyExpr, Callable[[Message, str], None]]) -> None:
        """Unregister (idempotent)."""
        with self._lock:
            if entry in self._subs:
                self._subs.remove(entry)
            self._cache.clear()

    def deliver(self, key: str, msg: Message) -> int:
        """Hand ``msg`` to every local subscriber of ``key``; how many there were."""
        with self._lock:
            handlers = self._cache.get(key)
            if handlers is None:
                ke = zenoh.KeyExpr(key)
                handlers = self._cache[key] = [h for k, h in self._subs if k.intersects(ke)]
        for h in handlers:
            h(msg, key)
        return len(handlers)


class _HubToken:
    """What Bus closes to unregister a hub handler."""

    def __init__(self, hub: LocalHub, entry: tuple[zenoh.KeyExpr, Callable[[Message, str], None]]) -> None:
        self._hub = hub
        self._entry = entry

    def close(self) -> None:
        self._hub.remove(self._entry)


class Publisher:
    """Encodes and puts messages on one key; numbers its messages with ``seq``.

    On a Bus with a LocalHub the Zenoh publisher reaches remote subscribers only, the message
    is encoded only while one matches, and the dict goes to the local subscribers directly.
    """

    def __init__(self, bus: Bus, key: str, heavy: bool) -> None:
        self.key = key
        self._bus = bus
        self._hub = bus.hub
        self._pub = bus.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP if heavy else zenoh.CongestionControl.BLOCK,
            express=True,
            priority=zenoh.Priority.DATA,
            allowed_destination=zenoh.Locality.REMOTE if self._hub is not None else None,
        )
        self._tick = f"out:{key.rsplit('/', 1)[-1]}"
        self._shm = shm_provider() if heavy and bus.profile.shm else None
        self._remote = False  # a subscriber elsewhere matches (LocalHub only)
        self._listener = None
        if self._hub is not None:
            # a listener keeps the answer: reading matching_status per put blocks on Zenoh's runtime
            # (measured in a direct group: detect p50 43 ms instead of 12.6 ms, frames dropped)
            self._listener = self._pub.declare_matching_listener(self._on_matching)
            self._remote = bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]
        self.seq = 0

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._remote = bool(status.matching)

    def next_seq(self) -> int:
        """The seq for the next message (monotonic per publisher)."""
        self.seq += 1
        return self.seq

    def put(self, msg: Message, *, check: bool = True) -> None:
        """Validate (with ``check``), encode and publish; an invalid message raises WireError.

        With a LocalHub: validated as the dict itself (no encoding), encoded only for a
        matching remote subscriber (before the local hand-over, so that a receiver here cannot
        change what leaves), then handed to the local subscribers.
        """
        if self._hub is None:
            self._send(msg, check)
        else:
            if check:
                wire.validate(msg)
            if self._remote:
                self._send(msg, False)
            self._hub.deliver(self.key, msg)
        self._bus.stats.tick(self._tick)

    def _send(self, msg: Message, check: bool) -> None:
        """Encode and put on Zenoh.

        Unchecked on a shared-memory publisher, the message is encoded straight into the
        buffer (wire.encode_parts: a Frame's pixels copied once).
        """
        if self._shm is None or check:
            self.put_bytes(wire.encode(msg, check=check))
            return
        head, tail = wire.encode_parts(msg)
        if not self._put_shm(head, tail):
            self._pub.put(head + tail)

    def put_bytes(self, payload: bytes) -> None:
        """Publish pre-encoded bytes (already validated by the caller); heavy ones from shared memory."""
        if not self._put_shm(payload, b""):
            self._pub.put(payload)

    def _put_shm(self, head: bytes, tail: bytes | bytearray) -> bool:
        """Put ``head + tail`` from a shared-memory buffer; False when it was not.

        Not: no pool, or smaller than SHM_MIN_BYTES; cannot: the pool is full (counted
        ``shm_full``). The caller then puts the bytes itself.
        """
        n_head, n = len(head), len(head) + len(tail)
        if self._shm is None or n < SHM_MIN_BYTES:
            return False
        try:
            buf = self._shm.alloc(n, zenoh.shm.GarbageCollect())
        except Exception:  # the pool is full (slow subscribers hold buffers): copy this one
            self._bus.stats.count("shm_full")
            return False
        buf[0:n_head] = head
        if n > n_head:
            buf[n_head:n] = tail
        self._pub.put(zenoh.ZBytes(buf))
        return True

    def close(self) -> None:
        """Undeclare the publisher."""
        if self._listener is not None:
            self._listener.undeclare()
        self._pub.undeclare()


class LatestSubscriber:
    """Keeps only the newest sample of a key (a ring of one): a slow reader skips, never queues.

    ``recv`` returns the newest valid message or None on timeout; samples overwritten
    before being read are counted as ``dropped`` (by seq gaps of the publisher).
    """

    def __init__(self, bus: Bus, key: str, expect: str | Iterable[str] | None) -> None:
        self.key = key
        self._bus = bus
        self._expect = expect
        # a ring of one kept here: the Zenoh callback overwrites it and wakes recv() at once
        # (polling a RingChannel with short sleeps cost ~2 % CPU idle and ~0.3 ms per frame)
        self._cv = threading.Condition()
        self._sample: zenoh.Sample | Message | None = None  # a dict: handed over by a LocalHub
        self._sub = bus.declare_subscriber(key, self._on_sample)
        self._local = bus.hub.add(key, self._on_message) if bus.hub is not None else None
        self._last_seq: dict[str, int] = {}
        self.dropped = 0

    def recv(self, timeout: float | None = None) -> Message | None:
        """Wait up to ``timeout`` s (None: forever) for the newest valid message."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            sample = self._recv_sample(remaining)
            if sample is None:
                return None
            msg = self._bus.decode_sample(sample, self._expect) if not isinstance(sample, dict) else sample
            if msg is not None:
                src, seq = msg["source"], msg["seq"]
                last = self._last_seq.get(src)
                if last is not None and seq > last + 1:
                    gap = seq - last - 1
                    self.dropped += gap
                    self._bus.stats.count("dropped", gap)
                self._last_seq[src] = seq
                return msg
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _on_sample(self, sample: zenoh.Sample | Message) -> None:
        with self._cv:
            self._sample = sample
            self._cv.notify()

    def _on_message(self, msg: Message, key: str) -> None:
        if self._bus.accept_local(msg, key, self._expect):
            self._on_sample(msg)

    def _recv_sample(self, timeout: float | None) -> zenoh.Sample | Message | None:
        with self._cv:
            self._cv.wait_for(lambda: self._sample is not None, timeout)
            sample, self._sample = self._sample, None
        return sample

    def close(self) -> None:
        """Undeclare the subscriber."""
        if self._local is not None:
            self._local.close()
        self._sub.undeclare()


class Bus:
    """One service's view of a Zenoh session, with health reporting. Use as a context manager.

    ``session``: a session shared with other services of this process (not closed by this
    Bus); default: a session of its own from ``profile``. ``hub``: the process's LocalHub
    (delivery ``direct``; see the module docstring).
    """

    def __init__(
        self,
        service: str,
        *,
        profile: BusProfile | None = None,
        vehicle: str = keys.DEFAULT_VEHICLE,
        instance: str | None = None,
        health_period_s: float = 1.0,
        session: zenoh.Session | None = None,
        hub: LocalHub | None = None,
    ) -> None:
        self.service = service
        self.vehicle = vehicle
        self.source = instance or service
        self.profile = profile or BusProfile.from_env()
        self.stats = HealthStats(service, self.source)
        self._once = _Once()
        self._closables: list[Any] = []
        self._stop = threading.Event()
        self._health_period_s = health_period_s
        self._health_thread: threading.Thread | None = None
        self.hub = hub
        self._owns_session = session is None
        if session is not None:
            self.session = session
            return
        try:
            self.session = zenoh.open(self.profile.to_config())
        except ConfigError:
            raise
        except Exception as err:
            raise ConfigError(f"cannot open a Zenoh session ({self.profile.mode}): {err}") from err

    # -- lifecycle --------------------------------------------------------------------

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Publish a last 'stopped' Health, undeclare everything and close the session."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._health_thread is not None:
            self._health_thread.join(timeout=2.0)
            try:
                self.stats.set_state("stopped")
                self._publish_health()
            except Exception as err:  # the session may already be gone; closing must not raise
                log.debug("final health not sent: %s", err)
        for c in reversed(self._closables):
            try:
                c.undeclare() if hasattr(c, "undeclare") else c.close()
            except Exception as err:  # undeclare after a dead link raises; nothing to do
                log.debug("undeclare failed: %s", err)
        if self._owns_session:
            self.session.close()

    @property
    def closed(self) -> bool:
        """True once close() ran."""
        return self._stop.is_set()

    # -- health -----------------------------------------------------------------------

    def start_health(self) -> None:
        """Publish Health on ``tagvio/<v>/health/<instance>`` every period, from a thread."""
        if self._health_thread is not None:
            return
        self._health_pub = self.session.declare_publisher(keys.health(self.vehicle, self.source))
        self._closables.append(self._health_pub)

        def loop() -> None:
            while not self._stop.wait(self._health_period_s):
                try:
                    self._publish_health()
                except Exception as err:  # a dead session must not kill the service thread
                    log.warning("health publish failed: %s", err)

        self._health_thread = threading.Thread(target=loop, name=f"{self.service}-health", daemon=True)
        self._health_thread.start()

    def _publish_health(self) -> None:
        self._health_pub.put(wire.encode(self.stats.snapshot(), check=False))

    # -- decode -----------------------------------------------------------------------

    def bad_input(self, key: str, err: WireError) -> None:
        """Count a bad message and log it once per key and kind."""
        self.stats.count("bad_input")
        self.stats.count(f"bad_input.{err.kind}")
        if self._once.first(key, err.kind):
            log.warning("%s: dropped bad message on %s (%s): %s", self.source, key, err.kind, err)

    def decode_sample(self, sample: zenoh.Sample, expect: str | Iterable[str] | None) -> Message | None:
        """Decode a sample's payload; None (counted, logged) when it is bad."""
        key = str(sample.key_expr)
        try:
            msg = wire.decode(sample.payload.to_bytes(), expect)
        except WireError as err:
            self.bad_input(key, err)
            return None
        self.stats.tick(f"in:{key.rsplit('/', 1)[-1]}")
        return msg

    def accept_local(self, msg: Message, key: str, expect: str | Iterable[str] | None) -> bool:
        """Whether a message handed over by the LocalHub is the expected kind (counted like decode).

        It was validated by its publisher in this process; only the schema name is checked.
        """
        if (
            expect is not None
            and msg["schema"] != expect
            and (isinstance(expect, str) or msg["schema"] not in expect)
        ):
            self.bad_input(key, WireError(f"expected {expect}, got {msg['schema']}", kind="schema"))
            return False
        self.stats.tick(f"in:{key.rsplit('/', 1)[-1]}")
        return True

    def declare_subscriber(self, key: str, handler: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
        """A raw Zenoh subscriber (remote publications only when a LocalHub delivers the local ones)."""
        origin = zenoh.Locality.REMOTE if self.hub is not None else None
        return self.session.declare_subscriber(key, handler, allowed_origin=origin)

    # -- pub/sub ------------------------------------------------------------------------

    def publisher(self, key: str, *, heavy: bool = False) -> Publisher:
        """A publisher on ``key``; ``heavy`` streams (images) drop under congestion instead of blocking."""
        pub = Publisher(self, key, heavy)
        self._closables.append(pub)
        return pub

    def subscribe(
        self,
        key: str,
        callback: Callable[[Message, str], None],
        *,
        expect: str | Iterable[str] | None = None,
    ) -> zenoh.Subscriber:
        """Call ``callback(msg, key)`` for every valid message; bad ones are counted and skipped.

        An exception in the callback is logged and counted (``callback_error``); the
        subscription lives on.
        """

        def call(msg: Message, msg_key: str) -> None:
            try:
                callback(msg, msg_key)
            except Exception:
                self.stats.count("callback_error")
                if self._once.first(key, "callback"):
                    log.exception("%s: callback for %s failed", self.source, key)

        def handler(sample: zenoh.Sample) -> None:
            msg = self.decode_sample(sample, expect)
            if msg is not None:
                call(msg, str(sample.key_expr))

        def local(msg: Message, msg_key: str) -> None:
            if self.accept_local(msg, msg_key, expect):
                call(msg, msg_key)

        if self.hub is not None:
            self._closables.append(self.hub.add(key, local))
        sub = self.declare_subscriber(key, handler)
        self._closables.append(sub)
        return sub

    def subscribe_latest(self, key: str, *, expect: str | Iterable[str] | None = None) -> LatestSubscriber:
        """A latest-only subscriber for heavy streams (frames): never a backlog."""
        sub = LatestSubscriber(self, key, expect)
        self._closables.append(sub)
        return sub

    # -- latched data ----------------------------------------------------------------------

    def serve(self, key: str, payload: Callable[[], bytes | None]) -> zenoh.Queryable:
        """Answer queries on ``key`` with ``payload()`` (latched data such as CameraInfo or the map)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                data = payload()
                if data is not None:
                    query.reply(key, data)
            except Exception:
                self.stats.count("query_error")
                if self._once.first(key, "query"):
                    log.exception("%s: serving %s failed", self.source, key)

        q = self.session.declare_queryable(key, on_query)
        self._closables.append(q)
        return q

    def get(
        self, key: str, *, expect: str | Iterable[str] | None = None, timeout: float = 2.0
    ) -> Message | None:
        """Query ``key`` and return the first valid reply, or None after ``timeout`` s."""
        for sample in self._query(key, timeout):
            msg = self.decode_sample(sample, expect)
            if msg is not None:
                return msg
        return None

    def get_bytes(self, key: str, *, timeout: float = 2.0) -> bytes | None:
        """Query ``key`` for raw bytes (the map's YAML text)."""
        for sample in self._query(key, timeout):
            return sample.payload.to_bytes()
        return None

    def _query(self, key: str, timeout: float) -> Iterable[zenoh.Sample]:
        """The replies to the first query of ``key`` that has any, asking again until ``timeout``.

        A query sent just after the session opened (or just after a restart of the queryable's
        process) finds no route yet and comes back empty at once, not after the timeout: the
        router's declarations are still on their way (a few ms on loopback). So an empty answer
        is retried, 5 ms later and then less and less often, until the timeout is spent.
        """
        deadline = time.monotonic() + timeout
        pause = 0.005
        while True:
            left = deadline - time.monotonic()
            replies = [r.ok for r in self.session.get(key, timeout=max(0.01, left)) if r.ok is not None]
            if replies:
                return replies
            left = deadline - time.monotonic()
            if left <= 0 or self.closed:
                return []
            time.sleep(min(pause, left))
            pause = min(0.5, 2 * pause)


def run_router(listen: Iterable[str] = (DEFAULT_ROUTER,), config_file: str | None = None) -> None:
    """Run a Zenoh router in this process until SIGINT/SIGTERM (no zenohd binary needed)."""
    import signal

    prof = BusProfile(mode="router", connect=(), listen=tuple(listen), config_file=config_file)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = zenoh.open(prof.to_config())
    log.info("zenoh router listening on %s", ", ".join(prof.listen))
    try:
        stop.wait()
    finally:
        session.close()
