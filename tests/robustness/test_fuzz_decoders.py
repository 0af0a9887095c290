"""Fuzz the wire decoder and the file loaders: bad input raises our typed error, nothing else.

hypothesis drives random bytes, mutated valid messages (wrong types, NaN/inf, huge arrays,
negative numbers, unknown schema versions) and mutated map/config/camera files.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import msgpack
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from samples import sample_messages

from tagvio import schema, wire
from tagvio.camera_model import parse_camera
from tagvio.config import load_config
from tagvio.errors import CameraError, ConfigError, MapError, WireError
from tagvio.tagmap import parse_map

NAMES = sorted(schema.MESSAGES)


@dataclass(frozen=True)
class FuzzConfig:
    rate_hz: float = 1.0
    mode: Literal["a", "b"] = "a"
    weights: tuple[int, ...] = ()
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str | None = None
    enabled: bool = True


hostile = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([float("nan"), float("inf"), -float("inf"), -1, -1e300, 2**63]),
    st.text(max_size=20),
    st.binary(max_size=40),
    st.lists(st.floats(allow_nan=True), max_size=6),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
    st.just([0.0] * 3000),
)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:3]):
            out += _paths(v, (*prefix, i))
    return out


def _set(obj: Any, path: tuple, value: Any) -> None:
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_decode_or_raise_wire_error(data: bytes) -> None:
    with contextlib.suppress(WireError):
        wire.decode(data)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(NAMES), st.data())
def test_mutated_messages_are_rejected_or_still_valid(name: str, data: st.DataObject) -> None:
    """Replace one field anywhere in a valid message by a hostile value."""
    msg = copy.deepcopy(sample_messages()[name])
    path = data.draw(st.sampled_from(_paths(msg)))
    value = data.draw(hostile)
    _set(msg, path, value)
    try:
        packed = msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return  # not even encodable: cannot be on the wire
    try:
        out = wire.decode(packed)
    except WireError:
        return

    # accepted: then every number the schema calls finite must be finite
    def finite(v: Any) -> bool:
        if isinstance(v, float):
            return math.isfinite(v)
        if isinstance(v, dict):
            return all(finite(x) for k, x in v.items() if k not in ("v", "pose_var"))
        if isinstance(v, list):
            return all(finite(x) for x in v)
        return True

    assert finite(out)


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(NAMES), st.sampled_from(["/0", "/2", "/10", "", "/1.1", "/x"]))
def test_unknown_schema_versions_are_schema_errors(name: str, suffix: str) -> None:
    msg = sample_messages()[name]
    msg["schema"] = schema.schema_family(name) + suffix
    try:
        wire.decode(msgpack.packb(msg, use_bin_type=True))
    except WireError as err:
        assert err.kind == "schema"
    else:
        raise AssertionError("an unknown schema version was accepted")


map_entry = st.fixed_dictionaries(
    {
        "id": st.one_of(st.integers(-5, 3000), st.floats(allow_nan=True), st.text(max_size=3)),
        "size": st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2, 2), st.none()),
        "position": st.one_of(
            st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4), st.text(max_size=3)
        ),
    }
)


@settings(max_examples=200, deadline=None)
@given(st.lists(map_entry, max_size=5), st.sampled_from(["tagStandard41h12", "tag36h11", "bogus", 7]))
def test_map_loader_raises_map_error_or_builds_a_sane_map(tags: list[dict], family: Any) -> None:
    doc = {"tagvio_map": 1, "family": family, "frame": "local_frd", "tags": tags}
    try:
        m = parse_map(doc, "fuzz.yaml")
    except MapError as err:
        assert "fuzz.yaml" in str(err)
        return
    for t in m:
        assert t.size > 0 and all(math.isfinite(v) for v in t.T_WA.reshape(-1))


@settings(max_examples=150, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(
            ["image_width", "image_height", "camera_matrix", "distortion_model", "distortion_coefficients"]
        ),
        hostile,
        max_size=5,
    )
)
def test_camera_loader_raises_camera_error(doc: dict) -> None:
    try:
        cam = parse_camera(doc, "cam.yaml")
    except CameraError:
        return
    assert cam.width > 0 and cam.height > 0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.dictionaries(
        st.sampled_from(["rate_hz", "mode", "weights", "offset", "name", "enabled", "unknown"]),
        hostile,
        max_size=4,
    )
)
def test_config_loader_raises_config_error(tmp_path: Path, values: dict) -> None:
    p = tmp_path / "fuzz.yaml"
    try:
        p.write_text(yaml.safe_dump(values))
    except yaml.YAMLError:
        return
    try:
        load_config(FuzzConfig, p)
    except ConfigError as err:
        assert str(p) in str(err)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(NAMES), st.data())
def test_fast_path_agrees_with_the_reference_check(name: str, data: st.DataObject) -> None:
    """The compiled predicate says "valid" exactly when the reference check passes."""
    msg = copy.deepcopy(sample_messages()[name])
    for _ in range(data.draw(st.integers(0, 2))):
        _set(msg, data.draw(st.sampled_from(_paths(msg))), copy.deepcopy(data.draw(hostile)))
    try:
        schema.MESSAGES[name].check(msg, name)
        reference = True
    except WireError:
        reference = False
    assert schema.FAST[name](msg) is reference


# -- every service's own config loader ---------------------------------------------------------


def _service_loaders() -> dict[str, tuple[type, Any]]:
    """service -> (Config class, load(path) as the service calls it)."""
    from services.camera.config import Config as Camera
    from services.detector.config import Config as Detector
    from services.detector.config import load as load_detector
    from services.estimator.config import Config as Estimator
    from services.estimator.service import load as load_estimator
    from services.offboard.config import Config as Offboard
    from services.px4bridge.config import Config as Px4bridge
    from services.recorder.config import Config as Recorder
    from services.sim.config import Config as Sim
    from services.viz.config import Config as Viz

    def plain(cls: type, prefix: str) -> Any:
        return lambda p: load_config(cls, p, env_prefix=prefix)

    return {
        "camera": (Camera, plain(Camera, "TAGVIO_CAMERA_")),
        "detector": (Detector, load_detector),
        "estimator": (Estimator, lambda p: load_estimator(str(p), {})),
        "offboard": (Offboard, plain(Offboard, "TAGVIO_OFFBOARD_")),
        "px4bridge": (Px4bridge, plain(Px4bridge, "TAGVIO_PX4BRIDGE_")),
        "recorder": (Recorder, plain(Recorder, "TAGVIO_RECORDER_")),
        "sim": (Sim, plain(Sim, "TAGVIO_SIM_")),
        "viz": (Viz, plain(Viz, "TAGVIO_VIZ_")),
    }


SERVICE_LOADERS = _service_loaders()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(sorted(SERVICE_LOADERS)), st.data())
def test_every_service_config_loader_raises_config_error(
    tmp_path: Path, service: str, data: st.DataObject
) -> None:
    """A hostile YAML for each service's Config: ConfigError naming the file, or a Config."""
    import dataclasses

    cls, load = SERVICE_LOADERS[service]
    names = [f.name for f in dataclasses.fields(cls)] + ["no_such_key"]
    values = data.draw(st.dictionaries(st.sampled_from(names), hostile, min_size=1, max_size=3))
    p = tmp_path / f"{service}.yaml"
    try:
        p.write_text(yaml.safe_dump(values))
    except yaml.YAMLError:
        return
    try:
        cfg = load(p)
    except ConfigError as err:
        assert str(p) in str(err) or p.name in str(err), (service, values, str(err))
        return
    assert isinstance(cfg, cls)
