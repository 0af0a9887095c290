"""px4bridge config, connection strings and the command line."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.px4bridge.config import ENV_PREFIX, Config
from services.px4bridge.link import Endpoint, parse_connection
from services.px4bridge.service import main
from tagvio.config import load_config
from tagvio.errors import ConfigError


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:127.0.0.1:14540", Endpoint("udpin:127.0.0.1:14540", 921600, True, "udp")),
        ("udpout:127.0.0.1:14580", Endpoint("udpout:127.0.0.1:14580", 921600, True, "udp")),
        ("tcp:127.0.0.1:5760", Endpoint("tcp:127.0.0.1:5760", 921600, False, "tcp")),
        ("serial:/dev/ttyACM0:57600", Endpoint("/dev/ttyACM0", 57600, False, "serial")),
        ("serial:/dev/ttyTHS1", Endpoint("/dev/ttyTHS1", 921600, False, "serial")),
        ("/dev/ttyACM0,921600", Endpoint("/dev/ttyACM0", 921600, False, "serial")),
        ("/dev/ttyUSB0", Endpoint("/dev/ttyUSB0", 921600, False, "serial")),
    ],
)
def test_connection_strings(url: str, expected: Endpoint) -> None:
    assert parse_connection(url) == expected


@pytest.mark.parametrize("url", ["", "udpin:14540", "bluetooth:xx", "/dev/ttyACM0,fast"])
def test_bad_connection_strings_name_the_problem(url: str) -> None:
    with pytest.raises(ConfigError, match="connection"):
        parse_connection(url)


def test_config_from_file_env_and_overrides(tmp_path: Path) -> None:
    """YAML < env < --set; types are checked; bad values name the key."""
    f = tmp_path / "bridge.yaml"
    f.write_text("connection: udpout:127.0.0.1:14580\noffboard: true\nsetpoint_hz: 30\n")
    cfg = load_config(
        Config,
        f,
        overrides={"estimator_name": "multitag"},
        env_prefix=ENV_PREFIX,
        env={"TAGVIO_PX4BRIDGE_NORTH_ALIGNED": "true"},
    )
    assert cfg.connection == "udpout:127.0.0.1:14580" and cfg.offboard and cfg.setpoint_hz == 30.0
    assert cfg.north_aligned and cfg.estimator_name == "multitag"
    with pytest.raises(ConfigError, match="setpoint_hz"):
        load_config(Config, None, overrides={"setpoint_hz": 5.0})
    with pytest.raises(ConfigError, match="time_domain"):
        load_config(Config, None, overrides={"time_domain": "gps"})
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(Config, None, overrides={"ofboard": True})
    with pytest.raises(ConfigError, match="link_timeout_s"):
        load_config(Config, None, overrides={"link_timeout_s": 0.5})
    with pytest.raises(ConfigError, match="timesync_burst_hz"):
        load_config(Config, None, overrides={"timesync_burst_hz": 5.0})  # below timesync_hz
    with pytest.raises(ConfigError, match="timesync_burst_hz"):
        load_config(Config, None, overrides={"timesync_burst_hz": float("nan")})
    with pytest.raises(ConfigError, match="timesync_wait_s"):
        load_config(Config, None, overrides={"timesync_wait_s": -0.1})


def test_offboard_is_off_by_default() -> None:
    """The bridge never commands the vehicle unless the user says so."""
    assert Config().offboard is False


def test_main_exits_2_on_a_bad_connection() -> None:
    assert main(["--connection", "bluetooth:xx"]) == 2
    assert main(["--set", "setpoint_hz=1"]) == 2
