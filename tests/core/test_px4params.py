"""tagvio.px4params: QGC .params files, PX4's bytewise INT32 encoding, the read-back diff."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from tagvio.errors import ConfigError
from tagvio.px4params import Param, diff, dump_params, from_wire, load_params, sitl_env, to_wire

REPO = Path(__file__).resolve().parents[2]


def test_shipped_files_load_and_round_trip(tmp_path: Path) -> None:
    """Every configs/px4/*.params loads; dump -> load gives the same parameters."""
    files = sorted((REPO / "configs" / "px4").glob("*.params"))
    assert files
    for f in files:
        params = load_params(f)
        assert {p.name for p in params} >= {"EKF2_EV_CTRL", "EKF2_HGT_REF", "EKF2_EV_DELAY"}
        out = tmp_path / f.name
        out.write_text(dump_params(params, header=f"copy of {f.name}"))
        assert load_params(out) == params


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("1\t1\tEKF2_EV_CTRL\t11", "5 columns"),
        ("1\t1\tEKF2_EV_CTRL\televen\t6", "bad value"),
        ("1\t1\tEKF2_EV_CTRL\t1.5\t6", "not a valid value"),
        ("1\t1\tEKF2_EVP_NOISE\tnan\t9", "not a valid value"),
        ("1\t1\tBAD-NAME\t1\t6", "bad parameter name"),
        ("1\t1\tEKF2_EV_CTRL\t1\t42", "unknown MAV_PARAM_TYPE"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path: Path, line: str, match: str) -> None:
    """A bad line is a ConfigError naming the file and line number."""
    f = tmp_path / "bad.params"
    f.write_text("# header\n" + line + "\n")
    with pytest.raises(ConfigError, match=match) as err:
        load_params(f)
    assert "bad.params:2" in str(err.value)


def test_duplicate_and_empty(tmp_path: Path) -> None:
    """A parameter given twice, or a file without parameters, is refused."""
    f = tmp_path / "dup.params"
    f.write_text("1\t1\tA\t1\t6\n1\t1\tA\t2\t6\n")
    with pytest.raises(ConfigError, match="twice"):
        load_params(f)
    f.write_text("# nothing\n")
    with pytest.raises(ConfigError, match="no parameters"):
        load_params(f)


def test_int32_travels_bytewise() -> None:
    """INT32 11 is sent as the float whose bytes are int32 11 (PX4), and decodes back; reals as is."""
    p = Param("EKF2_EV_CTRL", 11, 6)
    raw = to_wire(p)
    assert struct.pack("<f", raw) == struct.pack("<i", 11)
    assert from_wire(raw, 6) == 11
    r = Param("EKF2_EVP_NOISE", 0.02, 9)
    assert to_wire(r) == 0.02
    assert from_wire(to_wire(r), 9) == 0.02


def test_diff_uses_float32_precision() -> None:
    """A float32 read-back of 0.02 equals 0.02; a different value or a missing one is listed."""
    f32 = struct.unpack("<f", struct.pack("<f", 0.02))[0]
    wanted = [Param("EKF2_EVP_NOISE", 0.02, 9), Param("EKF2_EV_CTRL", 11, 6), Param("X", 1, 6)]
    assert diff(wanted, {"EKF2_EVP_NOISE": f32, "EKF2_EV_CTRL": 11.0, "X": 1.0}) == []
    assert diff(wanted, {"EKF2_EVP_NOISE": 0.021, "EKF2_EV_CTRL": 15.0}) == [
        ("EKF2_EVP_NOISE", "0.02", "0.021"),
        ("EKF2_EV_CTRL", "11", "15"),
        ("X", "1", "missing"),
    ]


def test_sitl_env() -> None:
    """PX4's rcS reads PX4_PARAM_<NAME>=value; integers without a decimal point."""
    env = sitl_env([Param("EKF2_EV_CTRL", 11, 6), Param("EKF2_EVP_NOISE", 0.005, 9)])
    assert env == {"PX4_PARAM_EKF2_EV_CTRL": "11", "PX4_PARAM_EKF2_EVP_NOISE": "0.005"}
