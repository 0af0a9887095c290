"""The Zenoh side both px4bridge services share: VisionPose and Setpoint callbacks, ekf/odometry out.

A service sets ``core`` (BridgeCore or ZenohCore: the same ``on_vision_pose`` / ``on_setpoint``),
``lock``, ``bus``, ``pub`` (the ekf/odometry publisher) and ``send`` (its transport's write).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from tagvio import keys
from tagvio.bus import Bus, Publisher
from tagvio.errors import TagvioError

log = logging.getLogger("tagvio.px4bridge")


class BridgeCallbacks:
    """Mixin: the Zenoh callbacks of a px4bridge service (module docstring)."""

    core: Any
    lock: threading.Lock
    bus: Bus
    pub: Publisher

    def send(self, out: list[Any]) -> None:
        """Write what the core returned to the autopilot (the transport's own)."""
        raise NotImplementedError

    def subscribe_inputs(self, estimator_name: str) -> None:
        """Subscribe the VisionPose of ``estimator_name`` and the Setpoint of this vehicle."""
        v = self.bus.vehicle
        self.bus.subscribe(keys.vo(v, estimator_name), self.on_vision_pose, expect="tagvio.VisionPose/1")
        self.bus.subscribe(keys.setpoint(v), self.on_setpoint, expect="tagvio.Setpoint/1")

    def on_vision_pose(self, msg: dict[str, Any], _key: str) -> None:
        """Zenoh callback: VisionPose -> the transport's pose message."""
        with self.lock:
            self.send(self.core.on_vision_pose(msg))

    def on_setpoint(self, msg: dict[str, Any], _key: str) -> None:
        """Zenoh callback: Setpoint -> the transport's setpoint messages (+ handshake)."""
        with self.lock:
            self.send(self.core.on_setpoint(msg))

    def publish(self, msgs: list[dict[str, Any]]) -> None:
        """Put the core's tagvio messages (Odometry) on ekf/odometry."""
        for m in msgs:
            m["seq"] = self.pub.next_seq()
            try:
                self.pub.put(m)
            except TagvioError as err:  # never expected: the core builds valid messages
                self.bus.stats.count("publish_error")
                log.warning("px4bridge: Odometry not published: %s", err)
