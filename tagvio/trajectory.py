"""The seed's trajectory generator (offboard_control_quintic), as a pure function of time.

Reads the seed's ``trajectoryParameters.yaml`` as it is (ROS 2 parameter file; ``test`` 0 =
square, 1 = step, 2 = hover; 3 = survey is tagvio's, for mapping flights) and samples the
reference at any time ``t`` (seconds since the generator started), with its velocity and
acceleration (the original left them zero).

Waypoints (ORIGINAL-CODE.md section 7.3), A = StartingPoint, Land = (A.x, A.y, 0):
- square, ``square_order: working`` (the seed's working branch, default):
  B = A + (0, -dY, 0), C = B + (dX, 0, 0), D = C + (0, dY, 0);
  ``square_order: humble`` (humble/root branches, first move along -x, the order of the
  thesis' figure 51): B = A + (-dX, 0, 0), C = B + (0, -dY, 0), D = C + (dX, 0, 0);
  sequence [A, B, B, C, C, D, D, A, A, Land, Land];
- step: up = (0, 0, -dZ), B = A + up, C = B + up, D = C + up,
  sequence [A, B, B, C, C, D, D, C, C, B, B, A, A, Land, Land];
- hover: [A, A + up, A + up, Land, Land].
- survey (tagvio's, not the seed's): a lawnmower of ``survey_lines`` lines along -x over the
  deltaX x deltaY rectangle whose +x, +y corner is A, lines deltaY / (survey_lines - 1)
  apart in -y, alternately -x and +x, then straight back to A:
  [A, L1e, L1e, L2s, L2s, L2e, L2e, ..., A, A, Land, Land]. Why: a map refinement needs
  every tag seen from several places; the square sees a ring of the map, and the ring's
  scale and warp are what its refined map gets wrong (configs/maps/README.md).

Timing (section 7.4): t_0 = MotionStart, then alternately + Tmotion and + Trest; segment j
goes wp_j -> wp_{j+1} over [t_j, t_{j+1}); before t_0 the reference is A (the take-off is
a step setpoint), after the last time point it is the last waypoint.

Each segment is the quintic with zero velocity and acceleration at both ends:
x(s) = x0 + D (10 s^3 - 15 s^4 + 6 s^5), s = tau / T, so v = D/T (30 s^2 - 60 s^3 + 30 s^4)
and a = D/T^2 (60 s - 180 s^2 + 120 s^3). Peak speed 1.875 D/T.

Frames: positions are in the map frame W (z down: z = -0.8 is 0.8 m above the floor), the
frame PX4 sees with EV fusion; yaw is the FRD body heading about +z (down) in that frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from tagvio.config import load_config
from tagvio.errors import ConfigError

Phase = Literal["takeoff", "motion", "rest", "land", "done"]
TEST_NAMES = {0: "square", 1: "step", 2: "hover", 3: "survey"}

# Seed parameters with no meaning here (debug printing).
_IGNORED = frozenset({"debug"})


@dataclass(frozen=True)
class TrajectoryParams:
    """The seed's parameters (names as in trajectoryParameters.yaml), seed code defaults.

    Attributes:
        test: 0 square, 1 step, 2 hover, 3 survey.
        MotionStart: seconds from start to the first motion (take-off time), s.
        Tmotion: duration of each motion, s.
        Trest: hover time between motions, s.
        StartingPoint: A in the map frame (z down), m.
        deltaX: square side along x, m.
        deltaY: square side along y, m.
        deltaZ: step height (each of three steps up), m.
        yaw: heading, rad. The seed's working branch hard-codes 1.5 pi; other branches -pi.
        square_order: ``working`` (A -> -y -> +x -> +y -> A) or ``humble`` (A -> -x -> -y -> +x).
        land_z: z of the landing point (0 = the floor of the seed maps), m.
        survey_lines: lines of the survey (>= 2).
    """

    test: int = 0
    MotionStart: float = 15.0
    Tmotion: float = 10.0
    Trest: float = 2.0
    StartingPoint: tuple[float, float, float] = (1.0, 1.0, -1.0)
    deltaX: float = 2.0
    deltaY: float = 2.0
    deltaZ: float = 0.25
    yaw: float = 1.5 * math.pi
    square_order: Literal["working", "humble"] = "working"
    land_z: float = 0.0
    survey_lines: int = 5

    def __post_init__(self) -> None:
        if self.test not in TEST_NAMES:
            raise ValueError(f"test must be 0 (square), 1 (step), 2 (hover) or 3 (survey), got {self.test}")
        if self.survey_lines < 2:
            raise ValueError(f"survey_lines must be >= 2, got {self.survey_lines}")
        if self.Tmotion <= 0 or self.Trest < 0 or self.MotionStart < 0:
            raise ValueError("Tmotion must be > 0, Trest and MotionStart >= 0")

    @property
    def name(self) -> str:
        """``square``, ``step``, ``hover`` or ``survey``."""
        return TEST_NAMES[self.test]


def load_trajectory(path: str | Path, overrides: dict[str, Any] | None = None) -> TrajectoryParams:
    """Load a seed ``trajectoryParameters.yaml`` (or the same keys in a plain mapping).

    Raises:
        ConfigError: naming the file and key of anything wrong.
    """
    return load_config(TrajectoryParams, path, overrides=overrides, ignore=_IGNORED)


@dataclass(frozen=True)
class Sample:
    """The reference at one time: position, velocity, acceleration (map frame), yaw, phase."""

    t: float
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    a: NDArray[np.float64]
    yaw: float
    yaw_rate: float
    phase: Phase
    segment: int


def quintic(s: float) -> tuple[float, float, float]:
    """Normalised quintic h(s) = 10 s^3 - 15 s^4 + 6 s^5 and its first two s-derivatives."""
    s = min(max(s, 0.0), 1.0)
    s2, s3 = s * s, s * s * s
    return (
        10 * s3 - 15 * s2 * s2 + 6 * s3 * s2,
        30 * s2 - 60 * s3 + 30 * s2 * s2,
        60 * s - 180 * s2 + 120 * s3,
    )


class Trajectory:
    """Waypoints and time points of one seed trajectory; ``sample(t)`` is the reference."""

    def __init__(self, params: TrajectoryParams) -> None:
        self.params = params
        pr = params
        A = np.asarray(pr.StartingPoint, dtype=np.float64)
        land = np.array([A[0], A[1], pr.land_z])
        if pr.test == 0:
            if pr.square_order == "working":
                B = A + np.array([0.0, -pr.deltaY, 0.0])
                C = B + np.array([pr.deltaX, 0.0, 0.0])
                D = C + np.array([0.0, pr.deltaY, 0.0])
            else:
                B = A + np.array([-pr.deltaX, 0.0, 0.0])
                C = B + np.array([0.0, -pr.deltaY, 0.0])
                D = C + np.array([pr.deltaX, 0.0, 0.0])
            wps = [A, B, B, C, C, D, D, A, A, land, land]
        elif pr.test == 1:
            up = np.array([0.0, 0.0, -pr.deltaZ])
            B, C = A + up, A + 2 * up
            D = C + up
            wps = [A, B, B, C, C, D, D, C, C, B, B, A, A, land, land]
        elif pr.test == 2:
            B = A + np.array([0.0, 0.0, -pr.deltaZ])
            wps = [A, B, B, land, land]
        else:
            wps = [A]
            gap = pr.deltaY / (pr.survey_lines - 1)
            for i in range(pr.survey_lines):
                y = A[1] - i * gap
                x_from, x_to = (A[0], A[0] - pr.deltaX) if i % 2 == 0 else (A[0] - pr.deltaX, A[0])
                if i > 0:  # the step over from the last line's end to this line's start
                    wps += [np.array([x_from, y, A[2]])] * 2
                wps += [np.array([x_to, y, A[2]])] * 2
            wps += [A, A, land, land]
        self.waypoints = np.array(wps, dtype=np.float64)
        times = [pr.MotionStart]
        for i in range(1, len(wps)):
            times.append(times[-1] + (pr.Tmotion if i % 2 == 1 else pr.Trest))
        self.times = np.array(times)
        # The last motion (to Land) and the rest after it are the landing.
        self.land_start = float(self.times[-3])

    @property
    def duration(self) -> float:
        """landTime: the last time point, s (75 s for the seed square)."""
        return float(self.times[-1])

    def sample(self, t: float) -> Sample:
        """The reference at ``t`` seconds since the generator started."""
        pr = self.params
        zero = np.zeros(3)
        if t < self.times[0]:
            return Sample(t, self.waypoints[0].copy(), zero, zero.copy(), pr.yaw, 0.0, "takeoff", -1)
        if t >= self.times[-1]:
            return Sample(t, self.waypoints[-1].copy(), zero, zero.copy(), pr.yaw, 0.0, "done", -1)
        j = int(np.searchsorted(self.times, t, side="right")) - 1
        t0, t1 = self.times[j], self.times[j + 1]
        T = t1 - t0
        p0, p1 = self.waypoints[j], self.waypoints[j + 1]
        d = p1 - p0
        h, dh, ddh = quintic((t - t0) / T)
        phase: Phase = "land" if t >= self.land_start else ("motion" if j % 2 == 0 else "rest")
        return Sample(t, p0 + d * h, d * dh / T, d * ddh / (T * T), pr.yaw, 0.0, phase, j)

    @property
    def analysis_end(self) -> float:
        """End of the analysed span: the end of the last motion before landing, s.

        Square and step return to A before landing; the hover at A after that return is
        not analysed (the thesis' windows stop there). The hover test analyses up to landing.
        """
        if self.params.test == 2:
            return self.land_start
        return float(self.times[-4])

    def stationary_windows(self, settle_s: float = 1.0, min_s: float = 2.0) -> list[tuple[str, float, float]]:
        """The thesis' analysis windows (section 4.8): per axis, where its reference is constant.

        For each axis, the stretches between two motions of that axis within
        [MotionStart, analysis_end], each starting ``settle_s`` after the previous motion
        of that axis ended; stretches shorter than ``min_s`` are dropped. Named like the
        thesis: X1, X2, Y1, Y2, Z (square), X, Y, Z1..Z5 (step); the index is dropped when
        an axis has a single window. Times in seconds since the generator started. For the
        seed step (15/3/6) this gives exactly the thesis' Z1..Z5 = [4, 9] ... [40, 45] s
        after MotionStart - 1 s (the thesis' time origin).
        """
        return stationary_windows_from_waypoints(
            self.waypoints, self.times, self.analysis_end, settle_s=settle_s, min_s=min_s
        )


def stationary_windows_from_waypoints(
    waypoints: NDArray[np.float64],
    times: NDArray[np.float64],
    end: float,
    *,
    settle_s: float = 1.0,
    min_s: float = 2.0,
) -> list[tuple[str, float, float]]:
    """See Trajectory.stationary_windows; ``(name, t0, t1)`` sorted by axis then time."""
    out: list[tuple[str, float, float]] = []
    for k, axis in enumerate("XYZ"):
        start = float(times[0])
        stretches: list[tuple[float, float]] = []
        for j in range(len(waypoints) - 1):
            seg_t0, seg_t1 = float(times[j]), float(times[j + 1])
            if seg_t0 >= end:
                break
            if abs(waypoints[j + 1][k] - waypoints[j][k]) > 1e-9:
                stretches.append((start, seg_t0))
                start = seg_t1 + settle_s
        stretches.append((start, end))
        stretches = [s for s in stretches if s[1] - s[0] >= min_s]
        for i, (a, b) in enumerate(stretches):
            name = axis if len(stretches) == 1 else f"{axis}{i + 1}"
            out.append((name, a, b))
    return out


def check_inside(params: TrajectoryParams, extent_xy: tuple[float, float, float, float]) -> None:
    """Raise ConfigError if a waypoint (other than Land) lies outside ``(xmin, ymin, xmax, ymax)``."""
    traj = Trajectory(params)
    xmin, ymin, xmax, ymax = extent_xy
    for wp in traj.waypoints:
        if not (xmin <= wp[0] <= xmax and ymin <= wp[1] <= ymax):
            raise ConfigError(
                f"trajectory waypoint ({wp[0]:.3f}, {wp[1]:.3f}) lies outside the map "
                f"[{xmin:.3f}, {xmax:.3f}] x [{ymin:.3f}, {ymax:.3f}]"
            )
