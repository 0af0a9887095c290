"""Config loader: typed fields, seed ROS 2 files, env and overrides, errors naming file and key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from tagvio.config import load_config, parse_overrides
from tagvio.errors import ConfigError
from tagvio.vehicle import load_vehicle


@dataclass(frozen=True)
class Demo:
    rate_hz: float = 20.0
    mode: Literal["a", "b"] = "a"
    weights: tuple[int, ...] = (1, 4, 16, 64)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str | None = None
    enabled: bool = True
    extra: list[str] = field(default_factory=list)


def test_defaults_file_env_override_precedence(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("rate_hz: 30\nmode: b\nweights: [1, 2]\n")
    c = load_config(Demo, p, env_prefix="T_", env={"T_RATE_HZ": "40", "T_NAME": "x"}, overrides={"mode": "a"})
    assert c.rate_hz == 40.0 and isinstance(c.rate_hz, float)
    assert c.mode == "a" and c.weights == (1, 2) and c.name == "x"


def test_seed_ros_parameters_and_translation(tmp_path: Path) -> None:
    p = tmp_path / "seed.yaml"
    p.write_text("node:\n  ros__parameters:\n    frame_weight: [1, 4, 16, 64]\n    debug: true\n")
    c = load_config(
        Demo, p, translate=lambda v, _s: {"weights": v.pop("frame_weight"), **v}, ignore=frozenset({"debug"})
    )
    assert c.weights == (1, 4, 16, 64)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"rate": 1}, r"unknown key\(s\) \['rate'\]"),
        ({"rate_hz": "fast"}, "rate_hz: expected a number"),
        ({"mode": "c"}, r"mode: expected one of \['a', 'b'\]"),
        ({"offset": [1, 2]}, "offset: expected 3 items"),
        ({"weights": [1, 2.5]}, r"weights\[1\]: expected an integer"),
        ({"enabled": 1}, "enabled: expected true or false"),
    ],
)
def test_errors_name_file_and_key(tmp_path: Path, values: dict, match: str) -> None:
    import yaml

    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(values))
    with pytest.raises(ConfigError, match=match) as err:
        load_config(Demo, p)
    assert str(p) in str(err.value)


def test_parse_overrides() -> None:
    assert parse_overrides(["a=1", "b=[1, 2]", "c=x"]) == {"a": 1, "b": [1, 2], "c": "x"}
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_overrides(["novalue"])


def test_vehicle_presets_carry_the_seed_extrinsics() -> None:
    """QR01: camera 0.105 m ahead of the body origin; HR01: 0.15 fwd, 0.035 left, 0.10 below."""
    q = load_vehicle("qr01")
    assert q.mass_kg == 0.5 and q.size_m == 0.25
    assert q.T_BC[:3, 3] == pytest.approx([0.105, 0, 0])
    h = load_vehicle("hr01")
    assert h.mass_kg == 3.5 and h.size_m == 0.695
    assert h.T_BC[:3, 3] == pytest.approx([0.15, -0.035, 0.1])
    # camera optical axis points down (body +z) on both
    for v in (q, h):
        assert v.T_BC[:3, :3] @ [0, 0, 1] == pytest.approx([0, 0, 1])
    with pytest.raises(ConfigError, match="unknown vehicle 'xx'"):
        load_vehicle("xx")
