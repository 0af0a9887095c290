"""The viz service's logging loop when messages arrive as fast as it logs them.

Found on one loaded core (issue 18 item 5): the loop drained its queue "until empty" before
anything else, so with a steady inflow it never got to rotate the .rrd segment (a 2 s
segment closed after 27 s), log an image or publish its Health gauges.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import rerun as rr

from services.viz.config import Config
from services.viz.service import VizService
from tagvio.health import HealthStats


class _Busy:
    """A logger that takes 1 ms per message, during which the next message arrives."""

    def __init__(self) -> None:
        self.service: VizService | None = None
        self.counts: dict[str, int] = {}
        self.handled = 0

    def handle(self, key: str, msg: dict[str, Any], recv_ns: int) -> bool:
        time.sleep(0.001)
        self.handled += 1
        assert self.service is not None
        self.service.on_message(msg, key)  # the inflow keeps the queue non-empty
        return True

    def relog_static(self) -> None:
        pass


def test_segments_rotate_while_messages_keep_arriving(tmp_path: Path) -> None:
    """Segments of 0.2 s, a queue that never empties for 1.5 s: new segments are still written."""
    cfg = Config(mode="save", rrd_path=str(tmp_path / "viz.rrd"), rrd_segment_s=0.2, images=False)
    bus: Any = SimpleNamespace(stats=HealthStats("viz"))
    rec = rr.RecordingStream("tagvio-test-viz-loop")
    rec.save(cfg.rrd_path)
    busy = _Busy()
    svc = VizService(cfg, bus, rec, busy)  # type: ignore[arg-type]
    busy.service = svc
    svc.on_message({"schema": "tagvio.Truth/1"}, "tagvio/uav0/truth")
    loop = threading.Thread(target=svc.run, kwargs={"duration_s": 1.5}, daemon=True)
    loop.start()
    loop.join(20.0)
    svc.stop.set()  # (the old loop never left its drain: stop it, then fail)
    loop.join(5.0)
    assert svc.segment >= 4, svc.segment  # 1.5 s / 0.2 s: 7 at most
    assert busy.handled > 100 and svc.queue, (busy.handled, len(svc.queue))  # it was busy to the end
    assert len(list(tmp_path.glob("viz-*.rrd"))) == svc.segment
