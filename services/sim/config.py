"""Configuration of the simulator service (frozen; loaded by tagvio.config.load_config).

Env prefix ``TAGVIO_SIM_`` (e.g. ``TAGVIO_SIM_MAVLINK_REMOTE=127.0.0.1:14541``); ``--set
key=value`` on the command line; nested sections (``ekf``, ``imu``) take a mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from services.sim.ekf import EkfParams
from services.sim.imu import ImuNoise


@dataclass(frozen=True)
class Config:
    """Every setting of the simulated vehicle, its autopilot and its MAVLink links."""

    vehicle: str = "qr01"  # preset name or vehicle file (dynamics/controller sections)
    seed: int = 1  # IMU noise and biases
    start_position: tuple[float, float, float] = (1.0, 1.0, 0.0)  # map frame W (z down), m
    start_yaw_deg: float = 0.0
    physics_hz: float = 500.0  # must divide 1e9 ns and be a multiple of imu_hz
    imu_hz: float = 250.0  # IMU, attitude and rate loops
    ekf_hz: float = 125.0  # EKF filter update and position loop (EKF2_PREDICT_US ~ 10 ms)
    truth_hz: float = 100.0  # tagvio.Truth/1 on Zenoh
    record_hz: float = 0.0  # >0: keep a truth/EKF history in memory (lockstep experiments)
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mean air velocity in W (indoors: 0)
    gust_sigma_mps: float = 0.0  # gusts: Gauss-Markov per axis, this standard deviation
    gust_tau_s: float = 2.0  # gust correlation time
    # commander (PX4 parameter names)
    com_of_loss_t: float = 1.0  # [COM_OF_LOSS_T] s without an offboard setpoint = lost
    com_obl_act: Literal["land", "hold"] = "land"  # [COM_OBL_ACT]
    com_pos_fs_delay: float = 1.0  # [COM_POS_FS_DELAY] s of invalid position before the failsafe
    com_disarm_land: float = 2.0  # [COM_DISARM_LAND] s landed before the automatic disarm
    com_disarm_prflt: float = 10.0  # [COM_DISARM_PRFLT] s armed without taking off
    mis_takeoff_alt: float = 1.0  # [MIS_TAKEOFF_ALT] m above the start for NAV_TAKEOFF
    arm_requires_position: bool = True  # refuse to arm without a valid local position
    # MAVLink
    sysid: int = 1
    compid: int = 1
    mavlink_bind: str = "127.0.0.1:14580"  # PX4 SITL onboard link: local port
    mavlink_remote: str = "127.0.0.1:14540"  # ... and the partner (the bridge's udpin)
    gcs_bind: str = ""  # e.g. 127.0.0.1:18570 (PX4 SITL GCS link); empty = no GCS link
    gcs_remote: str = "127.0.0.1:14550"  # QGroundControl / MAVSDK
    peer_sysids: tuple[int, ...] = ()  # accept traffic only from these systems (empty: any)
    stream_rates_hz: dict[str, float] = field(
        default_factory=lambda: {
            "HEARTBEAT": 1.0,
            "ATTITUDE_QUATERNION": 50.0,
            "ATTITUDE": 10.0,
            "LOCAL_POSITION_NED": 30.0,
            "ODOMETRY": 30.0,
            "HIGHRES_IMU": 50.0,
            "EXTENDED_SYS_STATE": 2.0,
            "SYS_STATUS": 1.0,
            "TIMESYNC": 10.0,
        }
    )
    # outgoing ODOMETRY velocity: "local_ned" (child LOCAL_NED, PX4 >= 1.14, EKF2 publishes NED
    # velocity) or "body_frd" (child BODY_FRD, velocity in body axes, PX4 <= 1.13)
    odometry_velocity_frame: Literal["local_ned", "body_frd"] = "local_ned"
    timesync_convergence_window: int = 500  # PX4 Timesync CONVERGENCE_WINDOW (samples)
    timesync_max_rtt_ms: float = 10.0  # PX4 MAX_RTT_SAMPLE
    ekf: EkfParams = field(default_factory=EkfParams)
    imu: ImuNoise = field(default_factory=ImuNoise)

    def __post_init__(self) -> None:
        """Validate the loop rates."""
        ratio = self.physics_hz / self.imu_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_hz {self.physics_hz} must be a multiple of imu_hz {self.imu_hz}")
        if abs(1e9 / self.physics_hz - round(1e9 / self.physics_hz)) > 1e-6:
            raise ValueError(f"physics_hz {self.physics_hz} must divide 1e9 ns")
        if self.com_of_loss_t <= 0:
            raise ValueError("com_of_loss_t must be > 0")
