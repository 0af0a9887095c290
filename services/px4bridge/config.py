"""Configuration of px4bridge: a frozen dataclass loaded by ``tagvio.config.load_config``.

Every field has a typed default; ``TAGVIO_PX4BRIDGE_<FIELD>`` env vars and ``--set key=value``
override the YAML file (see README.md for the meaning of each key).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ENV_PREFIX = "TAGVIO_PX4BRIDGE_"

TimeDomain = Literal["autopilot", "companion"]
Transport = Literal["mavlink", "zenoh"]
PayloadGuard = Literal["v1.17.0", "none"]


@dataclass(frozen=True)
class Config:
    """px4bridge settings (SI units; times in seconds unless the name says otherwise)."""

    # -- link ------------------------------------------------------------------------
    transport: Transport = "mavlink"
    """mavlink: ODOMETRY, SET_POSITION_TARGET_LOCAL_NED, COMMAND_LONG over ``connection``.
    zenoh: PX4's own Zenoh module (ZENOH_ENABLE 1) on our Zenoh router: px4_msgs CDR on the
    rmw_zenoh keys of /fmu/in and /fmu/out (zenohcore.py); ``connection`` is not used."""
    zenoh_domain: int = 0
    """transport zenoh: the ROS domain id of PX4's keys (PX4's ZENOH_DOMAIN_ID)."""
    zenoh_payload_guard: PayloadGuard = "v1.17.0"
    """transport zenoh: v1.17.0 cuts each payload to PX4 v1.17.0's subscriber limit (uORB size + 4;
    a VehicleOdometry then loses reset_counter and quality, see tagvio/px4msgs.py); none: full
    CDR, for a PX4 with the fix (PX4 pull request 27699)."""
    connection: str = "udpin:127.0.0.1:14540"
    """pymavlink connection string: udpin:HOST:PORT, udpout:HOST:PORT, serial:/dev/ttyACM0:921600
    or /dev/ttyACM0,921600. PX4 SITL sends to 14540 (offboard API port) from 14580."""
    baud: int = 921600
    """serial baud rate when the connection string names none."""
    target_system: int = 0
    """autopilot system id to talk to; 0 = bind to the first PX4/autopilot heartbeat seen."""
    target_component: int = 1
    """autopilot component id (MAV_COMP_ID_AUTOPILOT1)."""
    source_system: int = 0
    """our system id; 0 = the autopilot's (an onboard component shares its vehicle's sysid)."""
    source_component: int = 197
    """our component id: MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY."""
    heartbeat_hz: float = 1.0
    link_timeout_s: float = 3.0
    """no autopilot HEARTBEAT for this long = link lost (counted, Health degraded, state reset)."""
    reconnect_s: float = 1.0
    """the service reopens a failed serial/UDP connection after this delay."""

    # -- vision -> ODOMETRY --------------------------------------------------------------
    estimator_name: str = "main"
    """forward VisionPose from keys.vo(vehicle, estimator_name)."""
    north_aligned: bool = False
    """true: the map frame is NED (x north) -> frame_id MAV_FRAME_LOCAL_NED; else LOCAL_FRD."""
    max_age_s: float = 0.25
    """drop a VisionPose whose capture stamp is older than this when it reaches the bridge."""
    max_future_s: float = 0.5
    """drop a VisionPose stamped further than this in the future (clock mismatch)."""
    send_velocity: bool = True
    """forward VisionPose.v (map frame, rotated to body FRD) when present and finite."""
    time_domain: TimeDomain = "autopilot"
    """autopilot: time_usec = capture time in the autopilot's clock (our own TIMESYNC estimate),
    and we answer the autopilot's TIMESYNC with that same clock, so PX4's own offset is ~0.
    companion: time_usec = capture time in UNIX us and TIMESYNC answered with UNIX time (MAVROS
    style; PX4 converts with its own estimate)."""

    # -- timesync ----------------------------------------------------------------------
    timesync_hz: float = 10.0
    """TIMESYNC request rate once the estimate is converged and trusted."""
    timesync_burst_hz: float = 100.0
    """request rate while it is not (start, link loss, a clock jump suspected or detected), like
    NTP's iburst: 10 samples take 0.1 s instead of 1 s, and a jump is confirmed in 50 ms. A
    burst lasts ~0.1 s: 100 TIMESYNC of 29 bytes/s, harmless even on a 57600 baud radio."""
    timesync_wait_s: float = 0.5
    """time_domain autopilot: hold (drop) VisionPose for at most this long while timesync is not
    converged or a jump is suspected, instead of sending it mis-stamped; after that, send it
    with UNIX stamps (an autopilot that never answers TIMESYNC stamps it by arrival)."""
    timesync_window: int = 100
    """round trips kept (10 s at 10 Hz); the offset is the midpoint of the intersection of their
    bounds (one-way minimum filter, see timesync.py)."""
    timesync_min_samples: int = 10
    """samples needed before the estimate counts as converged."""
    timesync_max_rtt_s: float = 0.2
    """samples with a longer round trip are discarded."""
    timesync_tolerance_s: float = 0.005
    """slack added to each round trip's offset bounds: absorbs a remote clock read in ticks
    (a simulator) without moving the estimate (see timesync.py)."""
    timesync_jump_s: float = 0.05
    """5 consecutive low-RTT samples this far from the estimate = a clock jump: restart."""

    # -- telemetry -> ekf/odometry ------------------------------------------------------
    publish_ekf: bool = True

    # -- setpoints / offboard --------------------------------------------------------------
    forward_setpoints: bool = True
    """Setpoint -> SET_POSITION_TARGET_LOCAL_NED (PX4 ignores them unless in OFFBOARD)."""
    setpoint_hz: float = 20.0
    """re-send the newest setpoint at this rate (PX4 needs >= 2 Hz, we keep >= 10 Hz)."""
    setpoint_timeout_s: float = 0.5
    """stop streaming when no Setpoint arrived for this long (PX4's offboard-loss failsafe acts)."""
    use_velocity: bool = True
    use_acceleration: bool = True
    use_yaw_rate: bool = True
    offboard: bool = False
    """the user's consent: only then does the bridge switch to OFFBOARD, arm, and command LAND."""
    offboard_warmup: int = 10
    """setpoints streamed before requesting OFFBOARD (PX4 refuses without a live stream)."""
    offboard_require_vision_s: float = 1.0
    """start the handshake only after VisionPose has been forwarded without a gap (> 0.5 s) for
    this long, so that EKF2 has a position to arm with; 0 = do not wait (e.g. GPS flights)."""
    offboard_require_timesync_answers: int = 0
    """start the handshake only after this many of the autopilot's TIMESYNC requests have been
    answered on this link. PX4 v1.17 uses our ODOMETRY time_usec only after 500 accepted round
    trips (src/lib/timesync CONVERGENCE_WINDOW) and stamps vision with its arrival time before
    that: 500 = 50 s at PX4's default 10 Hz TIMESYNC stream (the px4-sitl backend raises it to
    100 Hz); 0 = do not wait."""
    command_timeout_s: float = 1.0
    """resend a COMMAND_LONG without an ACK after this (confirmation incremented)."""
    command_retries: int = 5

    def __post_init__(self) -> None:
        if self.transport == "zenoh" and self.time_domain != "autopilot":
            raise ValueError("transport zenoh needs time_domain autopilot (PX4 converts no stamp on Zenoh)")
        if not 1 <= self.source_component <= 255 or not 0 <= self.source_system <= 255:
            raise ValueError("source_system must be 0..255 and source_component 1..255")
        if not 0 <= self.target_system <= 255 or not 0 <= self.target_component <= 255:
            raise ValueError("target_system and target_component must be 0..255")
        for name in ("heartbeat_hz", "timesync_hz", "setpoint_hz"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0")
        if not self.timesync_hz <= self.timesync_burst_hz <= 1000.0:  # not: NaN fails too
            raise ValueError("timesync_burst_hz must be >= timesync_hz and <= 1000")
        if not self.timesync_wait_s >= 0:
            raise ValueError("timesync_wait_s must be >= 0")
        if self.setpoint_hz < 10.0 and self.forward_setpoints:
            raise ValueError("setpoint_hz must be >= 10 (PX4 offboard needs a steady stream)")
        if self.offboard_require_timesync_answers < 0:
            raise ValueError("offboard_require_timesync_answers must be >= 0")
        if self.timesync_window < 1:
            raise ValueError("timesync_window must be >= 1")
        if self.timesync_min_samples < 1:
            raise ValueError("timesync_min_samples must be >= 1")
        if self.max_age_s <= 0:
            raise ValueError("max_age_s must be > 0")
        if self.link_timeout_s < 1.5:
            raise ValueError(
                "link_timeout_s must be >= 1.5 (PX4 sends HEARTBEAT at 1 Hz: a shorter timeout flaps)"
            )
