"""Wire codec cost on the per-frame path: a 30-tag Detections and a 720x480 Frame.

Compares our spec validator with a generic JSON Schema validator (jsonschema) on the same
decoded message, so the "validation must be cheap" claim is a measured ratio.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from tagvio import schema, wire

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from samples import sample_messages, tag


def _median_us(fn: Any, n: int) -> float:
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t) * 1e6)


def run(quick: bool = False) -> dict[str, Any]:
    """Median microseconds of encode / decode+validate / validate / jsonschema validate."""
    import jsonschema

    n = 300 if quick else 2000
    det = sample_messages()["tagvio.Detections/1"]
    det["tags"] = [tag(i) for i in range(30)]
    data = wire.encode(det)
    plain = msgpack.unpackb(data)
    validator = jsonschema.Draft202012Validator(schema.json_schema("tagvio.Detections/1"))
    frame = sample_messages()["tagvio.Frame/1"]
    frame.update(width=720, height=480, data=bytes(720 * 480))
    fdata = wire.encode(frame)
    out = {
        "detections30_bytes": len(data),
        "detections30_encode_us": _median_us(lambda: wire.encode(det, check=False), n),
        "detections30_decode_validate_us": _median_us(lambda: wire.decode(data), n),
        "detections30_validate_us": _median_us(lambda: wire.validate(plain), n),
        "detections30_jsonschema_us": _median_us(lambda: validator.validate(plain), max(50, n // 10)),
        "frame720x480_decode_validate_us": _median_us(lambda: wire.decode(fdata), n),
    }
    out["jsonschema_over_ours"] = out["detections30_jsonschema_us"] / out["detections30_validate_us"]
    return out


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    return [
        f"Detections (30 tags, {r['detections30_bytes']} B): encode {r['detections30_encode_us']:.0f} us, "
        f"decode+validate {r['detections30_decode_validate_us']:.0f} us, validate {r['detections30_validate_us']:.0f} us",
        f"  jsonschema validate {r['detections30_jsonschema_us']:.0f} us = {r['jsonschema_over_ours']:.1f} x ours",
        f"Frame 720x480 mono8 decode+validate {r['frame720x480_decode_validate_us']:.0f} us",
    ]
