"""The ``zenoh`` transport of the px4bridge service: ZenohCore on the service's own Bus session.

PX4's Zenoh module is a client of the same Zenoh router as tagvio, so the bridge needs no link
of its own: it declares publishers on PX4's /fmu/in keys and subscribers on its /fmu/out keys
in its Bus session, and steps the core every TICK_S under one lock with the Zenoh callbacks.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from services.px4bridge.callbacks import BridgeCallbacks
from services.px4bridge.config import Config
from services.px4bridge.zenohcore import ZenohCore
from tagvio import keys
from tagvio.bus import Bus, Publisher
from tagvio.clock import WallClock

log = logging.getLogger("tagvio.px4bridge")

TICK_S = 0.01


class ZenohService(BridgeCallbacks):
    """The running bridge on PX4's Zenoh topics (same interface as service.Service)."""

    def __init__(self, cfg: Config, bus: Bus) -> None:
        self.cfg = cfg
        self.bus = bus
        self.core = ZenohCore(cfg, WallClock(), stats=bus.stats, source=bus.source)
        self.lock = threading.Lock()
        self.pub = bus.publisher(keys.ekf_odometry(bus.vehicle))
        self._px4_pubs: dict[str, Publisher] = {}
        for key, topic in self.core.subscriptions().items():
            bus.declare_subscriber(key, self._handler(topic))
        v = bus.vehicle
        self.subscribe_inputs(cfg.estimator_name)
        offboard = "ENABLED" if cfg.offboard else "off"
        log.info(
            "px4bridge: %s <-> PX4 on Zenoh, domain %d; offboard %s", keys.root(v), cfg.zenoh_domain, offboard
        )

    def _handler(self, topic: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            with self.lock:
                msgs = self.core.receive(topic, bytes(sample.payload.to_bytes()))
            self.publish(msgs)

        return on_sample

    def send(self, puts: list[Any]) -> None:
        """Put each payload on its PX4 key (publishers declared on first use)."""
        for key, payload in puts:
            pub = self._px4_pubs.get(key)
            if pub is None:
                pub = self._px4_pubs[key] = self.bus.publisher(key)
            pub.put_bytes(payload)

    def step(self) -> None:
        """One loop iteration: tick the core, update Health."""
        with self.lock:
            self.send(self.core.tick())
            state, message = self.core.health_state()
            self.bus.stats.set_state(state, message)

    def run(self, stop: threading.Event) -> int:
        """Step every TICK_S until ``stop`` is set."""
        while not stop.is_set():
            self.step()
            time.sleep(TICK_S)
        return 0

    def close(self) -> None:
        """Nothing of its own to close: the publishers and subscribers belong to the Bus."""
