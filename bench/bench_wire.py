"""Wire codec cost on the per-frame path: a 30-tag Detections and a 720x480 Frame.

Compares our spec validator with a generic JSON Schema validator (jsonschema) on the same
decoded message, so the "validation must be cheap" claim is a measured ratio; and with
msgspec (issue 17's candidate codec): typed Structs of the same Detections contract
(finite floats, fixed-length vectors, bounded lists, unknown fields ignored), msgpack
decode and validation in one pass, plus msgspec's untyped decode followed by our validator.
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


def _msgspec(data: bytes, det: dict[str, Any], n: int) -> dict[str, Any]:
    """msgspec on the same 30-tag Detections bytes; NaN rejected as ours does (checked)."""
    import msgspec

    from bench.msgspec_detections import Detections

    typed = msgspec.msgpack.Decoder(Detections)
    untyped = msgspec.msgpack.Decoder()
    enc = msgspec.msgpack.Encoder()
    bad = dict(det, tags=[dict(det["tags"][0], decision_margin=float("nan"))])
    try:
        typed.decode(wire.encode(bad, check=False))
        rejects_nan = False
    except msgspec.ValidationError:
        rejects_nan = True
    return {
        "detections30_msgspec_typed_decode_us": _median_us(lambda: typed.decode(data), n),
        "detections30_msgspec_untyped_decode_ours_validate_us": _median_us(
            lambda: wire.validate(untyped.decode(data)), n
        ),
        "detections30_msgspec_encode_us": _median_us(lambda: enc.encode(det), n),
        "detections30_msgspec_rejects_nan": rejects_nan,
        "msgspec_version": msgspec.__version__,
    }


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
    out.update(_msgspec(data, det, n))
    out["ours_over_msgspec_typed"] = (
        out["detections30_decode_validate_us"] / out["detections30_msgspec_typed_decode_us"]
    )
    return out


def table(r: dict[str, Any]) -> list[str]:
    """Printed lines."""
    return [
        f"Detections (30 tags, {r['detections30_bytes']} B): encode {r['detections30_encode_us']:.0f} us, "
        f"decode+validate {r['detections30_decode_validate_us']:.0f} us, validate {r['detections30_validate_us']:.0f} us",
        f"  jsonschema validate {r['detections30_jsonschema_us']:.0f} us = {r['jsonschema_over_ours']:.1f} x ours",
        f"Frame 720x480 mono8 decode+validate {r['frame720x480_decode_validate_us']:.0f} us",
        f"msgspec {r['msgspec_version']}: typed decode+validate {r['detections30_msgspec_typed_decode_us']:.0f} us "
        f"(ours {r['ours_over_msgspec_typed']:.1f} x that), untyped decode + our validate "
        f"{r['detections30_msgspec_untyped_decode_ours_validate_us']:.0f} us, encode "
        f"{r['detections30_msgspec_encode_us']:.0f} us; rejects NaN: {r['detections30_msgspec_rejects_nan']}",
    ]
