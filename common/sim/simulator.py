"""A physically motivated simulator of a Clearpath Jackal-class skid-steer robot in an indoor room.

What it produces, at 25 Hz (common/wire/channels.DT), in the layout of common/wire/channels.CHANNELS:
wheel ground speeds from the encoders (v_l, v_r), the IMU's specific force (ax, ay, az, gravity
included, +9.81 on z at rest) and angular rates (wx, wy, wz), each averaged over the 40 ms sample
interval, plus a VIO label (x, y, θ) in the frame of the start pose, as a RealSense T265 gives it.

Why raw wheel odometry drifts here (and on the real robot): the stock diff-drive calibration
(radius 0.098 m, track 1.5 × 0.37559 m) is right on one floor at one kind of motion only. The true
wheel radius is 1.5 % larger (tyre wear/pressure), the effective track width χ·B of the skid-steer
ICR model changes with the floor patch and grows in turns in place, the tyres slip longitudinally
under acceleration and braking, and the body skids sideways in turns. Sensor noise is realistic,
not exaggerated; it is not what makes the odometry drift.

Timing convention: sample i has time t_i = i·DT and describes the interval (t_{i-1}, t_i]:
u[i] is the average of the physics-rate measurements in that interval, truth[i] and label[i] are
the poses at t_i. The robot rests before t = 0, so u[0] is a rest measurement and truth[0] = 0.

The physics runs at JackalParams.physics_rate_hz (200 Hz) in plain Python floats (the dynamics are
sequential); everything that does not feed back into the motion (IMU, encoders, VIO errors) is
computed afterwards with numpy. Every noise source has its own random generator, so a run split
into chunks gives exactly the same numbers as one run of the total length.

See docs/simulator.md for the equations, the parameter values and their reasons.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from odomlearn.common.odometry import se2
from odomlearn.common.odometry.robot import RobotDescription, default_robot
from odomlearn.common.wire.channels import DT, N_CHANNELS, RATE_HZ

log = logging.getLogger(__name__)

SIMULATOR_VERSION = "1.1"
PROFILES = ("teleop", "round", "infinite", "irregular", "session")
TWO_PI = 2.0 * math.pi


# ----------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Floor:
    """One kind of floor. rect = (x0, y0, x1, y1) [m] in the room frame; None for the default floor."""

    name: str
    chi: float  # [-] ICR track expansion factor χ: effective track = χ·B (Mandow et al. 2007)
    slip_stiffness: float  # [-] longitudinal traction / weight per unit slip ratio (tyre slip stiffness)
    mu: float  # [-] friction coefficient: traction limit μ·g on the ground acceleration
    lateral_skid: float  # [s] outward body lateral speed per unit centripetal demand (vy = −k·v·ω)
    x_icr: float  # [m] forward offset of the body ICR (vy = −x_icr·ω), load-distribution driven
    vibration: float  # [rad] roll/pitch vibration std at 0.4 m/s (joints, texture of the floor)
    rect: tuple[float, float, float, float] | None = None


#: The reference floor: Clearpath's wheel_separation_multiplier 1.5 is right here for wide turns.
TILES = Floor("tiles", chi=1.50, slip_stiffness=6.0, mu=0.60, lateral_skid=0.03, x_icr=0.010, vibration=0.0015)
#: A rug in one corner: more lateral scrubbing resistance (larger χ), softer (more slip per traction).
CARPET = Floor(
    "carpet",
    chi=1.58,
    slip_stiffness=4.0,
    mu=0.80,
    lateral_skid=0.02,
    x_icr=0.015,
    vibration=0.0008,
    rect=(0.6, 0.5, 3.6, 3.2),
)
#: A smooth lacquered wooden area: low friction, so the tracks skid easily (smaller χ), more slip.
LACQUERED = Floor(
    "lacquered",
    chi=1.42,
    slip_stiffness=3.0,
    mu=0.35,
    lateral_skid=0.06,
    x_icr=0.005,
    vibration=0.0005,
    rect=(4.6, 2.8, 7.6, 5.6),
)


@dataclass(frozen=True)
class JackalParams:
    """Every parameter of the simulated robot, its sensors and its room (units in the comments)."""

    # --- wheels and track: the robot description (deploy/robots/jackal.yaml) gives the nominal values ---
    robot: RobotDescription = field(default_factory=default_robot)
    wheel_radius_scale: float = 1.015  # [-] real rolling radius / URDF radius (+1.5 %: tyre wear / pressure)
    wheel_radius_asymmetry: float = 0.001  # [-] right radius larger than left by this fraction (uneven load)

    # --- floor and skid-steer slip ---
    floor_default: Floor = TILES  # the floor everywhere outside the patches
    floor_patches: tuple[Floor, ...] = (CARPET, LACQUERED)  # rectangles of other floors (non-overlapping)
    floor_blend: float = 0.25  # [m] width of the blend across a patch edge (≈ robot half-length)
    spin_chi_gain: float = 0.04  # [-] χ grows by this fraction in a turn in place (ICRs move outward)
    slip_speed_floor: float = 0.10  # [m/s] speed below which the slip ratio is taken relative to it
    lateral_skid_tau: float = 0.15  # [s] time constant of the body's lateral skid velocity
    motor_tau: float = 0.03  # [s] wheel speed loop time constant (motor driver PID)

    # --- limits ---
    v_max: float = 0.4  # [m/s] the paper's linear velocity limit (cmd_vel clip)
    w_max: float = 1.0  # [rad/s] the paper's angular velocity limit (cmd_vel clip)
    accel_max: float = 2.5  # [m/s²] base's linear acceleration/braking limit (traction, motors)
    yaw_accel_max: float = 6.0  # [rad/s²] base's angular acceleration limit
    profile_v_max: float = 0.38  # [m/s] drivers ask for at most this: true v ≤ 0.4 with the +1.5 % radius
    profile_w_max: float = 0.90  # [rad/s] ditto for ω: true ω = ω_cmd·1.5·1.015/χ stays ≤ 1 on χ = 1.42

    # --- room ---
    room_size: tuple[float, float] = (8.0, 6.0)  # [m] room extent in x and y, walls at 0 and size
    start_xy: tuple[float, float] = (4.0, 3.0)  # [m] start position in the room (its centre)
    wall_margin: float = 0.5  # [m] drivers keep paths and look-ahead points this far inside the walls

    # --- wheel encoders ---
    encoder_ticks_per_rev: int = 2048  # [1/rev] quadrature counts per wheel turn (assumed; not published)
    encoder_timing_jitter: float = 0.0002  # [s] std of the time base of the 40 ms tick difference (MCU jitter)

    # --- IMU (MEMS class, e.g. the Jackal's internal IMU) ---
    gravity: float = 9.81  # [m/s²]
    acc_noise_density: float = 0.003  # [m/s²/√Hz] accelerometer white noise (≈ 300 µg/√Hz)
    gyro_noise_density: float = 3.5e-4  # [rad/s/√Hz] gyro white noise: 0.005 rad/s per 200 Hz sample
    acc_bias_std: float = 0.03  # [m/s²] turn-on accelerometer bias per axis (after factory cal)
    gyro_bias_std: float = 0.002  # [rad/s] turn-on gyro bias per axis (after start-up calibration)
    acc_bias_walk: float = 3e-4  # [m/s³/√Hz] accelerometer bias random walk
    gyro_bias_walk: float = 2e-5  # [rad/s²/√Hz] gyro bias random walk
    # Scale factor and cross-axis sensitivity: properties of the robot's IMU unit, the same in every run
    # (measured rate = M · true rate). M is drawn once, with gyro_unit_seed, from a consumer MEMS gyro's
    # datasheet limits (InvenSense MPU-9250, PS-MPU-9250A-01 rev 1.1, table 1: sensitivity scale factor
    # tolerance ±3 % at 25 °C, cross-axis sensitivity ±2 %) taken as 3σ of a normal spread.
    gyro_scale_std: float = 0.01  # [-] per axis: the diagonal of M is 1 + s
    gyro_cross_axis_std: float = 0.0067  # [-] each off-diagonal of M
    gyro_unit_seed: int = 0  # which unit (0: this simulated Jackal's)
    pitch_per_accel: float = 0.003  # [rad/(m/s²)] chassis pitches back on its tyres when accelerating
    roll_per_accel: float = 0.003  # [rad/(m/s²)] chassis rolls outward in turns
    tilt_tau: float = 0.05  # [s] time constant of that tyre-compliance tilt
    vibration_tau: float = 0.03  # [s] correlation time of the floor-induced vibration
    vibration_az_gain: float = 100.0  # [m/s² per rad] vertical acceleration per rad of vibration

    # --- VIO labels (RealSense T265 in one room) ---
    vio_pos_noise: float = 0.001  # [m] white noise per axis
    vio_yaw_noise: float = 0.001  # [rad] white noise
    vio_pos_walk: float = 0.005  # [m/√m] position random walk per √(distance travelled)
    vio_yaw_walk: float = 0.001  # [rad/√m] yaw random walk per √(distance travelled)
    vio_scale_std: float = 0.002  # [-] std of the (fixed per run) VIO scale error
    vio_dropout_rate: float = 3.0 / 600.0  # [1/s] dropouts per second (≈ 3 per 10 minutes)
    vio_dropout_min: float = 0.5  # [s] shortest dropout
    vio_dropout_max: float = 2.0  # [s] longest dropout
    vio_first_dropout_after: float = 5.0  # [s] no dropout in the first seconds (tracking just initialised)
    # Long outages ("dark rooms": no features for the camera), besides the short dropouts above. Off by
    # default: the default output (and every committed data set) is unchanged.
    vio_outages: tuple[tuple[float, float], ...] = ()  # [s] scheduled (start, duration) pairs
    vio_outage_rate: float = 0.0  # [1/s] random ones, a Poisson process (0: none)
    vio_outage_min: float = 30.0  # [s] shortest random outage
    vio_outage_max: float = 120.0  # [s] longest random outage
    vio_outage_first_after: float = 300.0  # [s] no random outage before this (let the model learn first)

    # --- simulation ---
    physics_rate_hz: float = 200.0  # [Hz] physics/IMU rate; an integer multiple of 25 Hz

    def gyro_sensitivity(self) -> np.ndarray:
        """The IMU unit's gyro sensitivity matrix M (3×3): scale factors on the diagonal, cross-axis off it."""
        r = np.random.default_rng([self.gyro_unit_seed, 3])
        M = np.eye(3) + r.normal(0.0, self.gyro_cross_axis_std, size=(3, 3))
        M[np.diag_indices(3)] = 1.0 + r.normal(0.0, self.gyro_scale_std, size=3)
        return M

    def __post_init__(self) -> None:
        ratio = self.physics_rate_hz / RATE_HZ
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_rate_hz must be a multiple of {RATE_HZ} Hz, got {self.physics_rate_hz}")
        for start, dur in self.vio_outages:
            if not (start >= 0.0 and dur > 0.0):
                raise ValueError(f"VIO outage ({start}, {dur}): start must be ≥ 0 s and duration > 0 s")
        if self.vio_outage_rate < 0.0 or not 0.0 < self.vio_outage_min <= self.vio_outage_max:
            raise ValueError("VIO outages: rate ≥ 0 and 0 < min ≤ max are required")

    @property
    def steps_per_sample(self) -> int:
        return int(round(self.physics_rate_hz / RATE_HZ))

    @property
    def wheel_radius_nominal(self) -> float:
        """[m] the radius the controller and the encoders assume (the robot description's)."""
        return self.robot.wheel_radius * self.robot.wheel_radius_multiplier

    @property
    def wheel_radius_true(self) -> float:
        """[m] the real rolling radius."""
        return self.robot.wheel_radius * self.wheel_radius_scale

    @property
    def track_geometric(self) -> float:
        """[m] left–right wheel distance B."""
        return self.robot.track

    @property
    def track_nominal(self) -> float:
        """[m] effective track of the stock calibration (wheel_separation_multiplier × B)."""
        return self.robot.track_eff

    def floors(self) -> tuple[Floor, ...]:
        """All floors, index 0 the default: the indices used in SimTrace.floor."""
        return (self.floor_default,) + tuple(self.floor_patches)


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


@dataclass
class RawStreams:
    """High-rate streams at the physics rate (M = N · steps_per_sample rows), start frame."""

    t: np.ndarray  # (M,) s, time at the end of each physics step
    pose: np.ndarray  # (M, 3) true pose (x, y, θ) in the start frame
    twist: np.ndarray  # (M, 3) true body twist (vx, vy, ω) [m/s, m/s, rad/s]
    wheel_speed: np.ndarray  # (M, 2) measured (v_l, v_r) [m/s]: tick difference over the last 40 ms × r_nominal
    wheel_angle: np.ndarray  # (M, 2) measured wheel angles [rad] (tick counts, 0 at start)
    imu_acc: np.ndarray  # (M, 3) measured specific force [m/s²], gravity on +z
    imu_gyro: np.ndarray  # (M, 3) measured angular rate [rad/s]

    def __len__(self) -> int:
        return len(self.t)

    @staticmethod
    def concat(parts: Sequence[RawStreams]) -> RawStreams:
        names = ("t", "pose", "twist", "wheel_speed", "wheel_angle", "imu_acc", "imu_gyro")
        return RawStreams(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


@dataclass
class SimTrace:
    """25 Hz output of the simulator (N samples). See the module docstring for the timing."""

    t: np.ndarray  # (N,) s since the start; t[0] = 0 in the first chunk; continues across chunks
    u: np.ndarray  # (N, 8) fused measurements in common/wire/channels.CHANNELS order
    label: np.ndarray  # (N, 3) VIO pose (x, y, θ) in the start frame; held at the last valid value in dropouts
    label_valid: np.ndarray  # (N,) bool, False during VIO dropouts
    truth: np.ndarray  # (N, 3) true pose in the start frame
    truth_room: np.ndarray | None = None  # (N, 3) true pose in the room frame (walls at 0 and room_size)
    twist: np.ndarray | None = None  # (N, 3) true body twist (vx, vy, ω) at t_i
    cmd: np.ndarray | None = None  # (N, 2) commanded (v, ω) during the interval of sample i
    floor: np.ndarray | None = None  # (N,) int8 index into JackalParams.floors() under the robot
    raw: RawStreams | None = None  # physics-rate streams when run(..., raw=True)
    info: dict = field(default_factory=dict)  # profile, seed, version, room start pose

    def __len__(self) -> int:
        return len(self.t)

    @staticmethod
    def concat(parts: Sequence[SimTrace]) -> SimTrace:
        """Join consecutive chunks of one simulator (as returned by successive run() calls)."""
        if not parts:
            raise ValueError("nothing to concatenate")

        def cat(name):
            vals = [getattr(p, name) for p in parts]
            return None if any(v is None for v in vals) else np.concatenate(vals)

        raws = [p.raw for p in parts if p.raw is not None]
        return SimTrace(
            t=cat("t"),
            u=cat("u"),
            label=cat("label"),
            label_valid=cat("label_valid"),
            truth=cat("truth"),
            truth_room=cat("truth_room"),
            twist=cat("twist"),
            cmd=cat("cmd"),
            floor=cat("floor"),
            raw=RawStreams.concat(raws) if len(raws) == len(parts) else None,
            info=dict(parts[0].info),
        )

    def append(self, other: SimTrace) -> SimTrace:
        return SimTrace.concat([self, other])


# ----------------------------------------------------------------------------------------------
# Room geometry helpers
# ----------------------------------------------------------------------------------------------


def _ray_to_wall(x: float, y: float, th: float, w: float, h: float) -> float:
    """Distance from (x, y) along heading th to the room boundary [0, w] × [0, h]."""
    c, s = math.cos(th), math.sin(th)
    d = math.inf
    if c > 1e-9:
        d = min(d, (w - x) / c)
    elif c < -1e-9:
        d = min(d, -x / c)
    if s > 1e-9:
        d = min(d, (h - y) / s)
    elif s < -1e-9:
        d = min(d, -y / s)
    return max(d, 0.0)


def _walk(start: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """Random-walk states start + Σ increments, summed sequentially from the carried start value so
    that a run split into chunks gives bit-identical numbers to one long run."""
    return np.cumsum(np.concatenate([start[None, :], increments]), axis=0)[1:]


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


# ----------------------------------------------------------------------------------------------
# Drive profiles: the "operator". Each is called at 25 Hz with the true room pose (the operator sees
# the robot) and returns the commanded (v, ω) for the next 40 ms.
# ----------------------------------------------------------------------------------------------


class _Profile:
    def __init__(self, p: JackalParams, rng: np.random.Generator) -> None:
        self.p = p
        self.rng = rng
        self.W, self.H = p.room_size
        self.vmax, self.wmax = p.profile_v_max, p.profile_w_max

    def start_heading(self) -> float:
        return float(self.rng.uniform(-math.pi, math.pi))

    def command(self, t: float, x: float, y: float, th: float) -> tuple[float, float]:
        raise NotImplementedError

    # Shared operator habits -------------------------------------------------------------------
    def _centre_error(self, x: float, y: float, th: float) -> float:
        """Heading error towards the room centre (rad, wrapped)."""
        return se2.wrap_scalar(math.atan2(self.H / 2 - y, self.W / 2 - x) - th)

    def _heading_into_wall(self, x: float, y: float, th: float, v: float, look: float) -> bool:
        """True when a point `look` metres ahead (behind when reversing) leaves the safe area."""
        m = self.p.wall_margin
        d = look if v >= 0 else -look
        px, py = x + d * math.cos(th), y + d * math.sin(th)
        return not (m < px < self.W - m and m < py < self.H - m)


class _Teleop(_Profile):
    """Random teleoperation (training): smooth random (v, ω) segments, stops, spins, brisk dashes."""

    KINDS = ("cruise", "curve", "spin", "stop", "slow", "brisk")
    WEIGHTS = (0.28, 0.30, 0.10, 0.10, 0.10, 0.12)

    def __init__(self, p, rng):
        super().__init__(p, rng)
        self.seg_end = 0.0
        self.vt = self.wt = 0.0  # segment target
        self.vc = self.wc = 0.0  # smoothed joystick command
        self.tau = 0.5
        self.avoiding = False
        self.then_stop = False

    def _new_segment(self, t, x, y, th):
        r = self.rng
        if self.then_stop:  # the hard braking that ends a brisk dash
            self.then_stop = False
            self.vt, self.wt, self.tau = 0.0, 0.0, 0.05
            self.seg_end = t + r.uniform(0.5, 1.5)
            return
        kind = self.KINDS[int(r.choice(len(self.KINDS), p=self.WEIGHTS))]
        self.tau = r.uniform(0.25, 0.8)  # how quickly the operator moves the stick
        if kind == "cruise":
            self.vt, self.wt, dur = r.uniform(0.15, self.vmax), _clip(r.normal(0.0, 0.15), 0.3), r.uniform(2, 6)
        elif kind == "curve":
            self.vt = r.uniform(0.1, self.vmax)
            self.wt = r.choice((-1.0, 1.0)) * r.uniform(0.25, self.wmax)
            dur = r.uniform(1.5, 5.0)
        elif kind == "spin":
            self.vt, self.wt, dur = 0.0, r.choice((-1.0, 1.0)) * r.uniform(0.4, self.wmax), r.uniform(1, 4)
        elif kind == "stop":
            self.vt, self.wt, dur = 0.0, 0.0, r.uniform(0.5, 2.5)
        elif kind == "slow":
            self.vt, self.wt, dur = r.uniform(-0.15, 0.15), r.uniform(-0.5, 0.5), r.uniform(1, 3)
            if self.vt < 0 and _ray_to_wall(x, y, th + math.pi, self.W, self.H) < 1.5:
                self.vt = -self.vt  # no room behind: drive forward instead
        else:  # brisk: strong acceleration, then a hard braking
            self.vt, self.wt, dur = self.vmax * r.uniform(0.8, 1.0), _clip(r.normal(0.0, 0.3), 0.6), r.uniform(1, 2.5)
            self.tau, self.then_stop = 0.05, True
        self.seg_end = t + dur

    def command(self, t, x, y, th):
        moving = abs(self.vc) > 0.05 or abs(self.vt) > 0.05
        if not self.avoiding and moving and self._heading_into_wall(x, y, th, self.vc or self.vt, 1.0):
            self.avoiding, self.then_stop = True, False
        if self.avoiding:
            # Slow down and turn back towards the room centre, as an operator does near a wall.
            err = self._centre_error(x, y, th)
            if abs(err) < 0.35:
                self.avoiding = False
                self.seg_end = t  # start a fresh segment, now heading away from the wall
            else:
                self.vt = 0.08 if abs(err) < 1.2 else 0.0
                self.wt = _clip(2.0 * err, self.wmax)
                self.tau = 0.25
        if not self.avoiding and t >= self.seg_end:
            self._new_segment(t, x, y, th)
        a = 1.0 - math.exp(-DT / self.tau)
        self.vc += (self.vt - self.vc) * a
        self.wc += (self.wt - self.wc) * a
        return self.vc, self.wc


class _Session(_Teleop):
    """A working teleoperation session (the outage protocol): teleop, plus the operator's pauses.

    Besides teleop's short stops, about once in 40 segments (every ≈ 2 min) the operator stops for
    5–30 s (looks around, talks, re-plans) and releases the deadman: once the smoothed stick is
    near zero the command is exactly zero, as a teleop node sends when the button is let go.
    """

    PAUSE_PROB = 0.025
    PAUSE_S = (5.0, 30.0)

    def __init__(self, p, rng):
        super().__init__(p, rng)
        self.pausing = False

    def _new_segment(self, t, x, y, th):
        self.pausing = False
        if not self.then_stop and self.rng.random() < self.PAUSE_PROB:
            self.pausing = True
            self.vt = self.wt = 0.0
            self.tau = 0.3
            self.seg_end = t + self.rng.uniform(*self.PAUSE_S)
            return
        super()._new_segment(t, x, y, th)

    def command(self, t, x, y, th):
        v, w = super().command(t, x, y, th)
        if self.pausing and not self.avoiding and abs(v) < 0.02 and abs(w) < 0.05:
            self.vc = self.wc = 0.0  # deadman released
            return 0.0, 0.0
        return v, w


class _PathFollower(_Profile):
    """Follows a polyline (5 cm spacing) with pure pursuit on the true pose, speed limited by curvature."""

    DS = 0.05
    ACCEL = 0.6  # [m/s²] the operator's gentle speed ramp on these test drives

    def __init__(self, p, rng):
        super().__init__(p, rng)
        self.px: list[float] = []
        self.py: list[float] = []
        self.pk: list[float] = []  # signed curvature [1/m]
        self.pv: list[float] = []  # nominal speed [m/s]
        self.end_heading = 0.0
        self.j = 0
        self.vc = 0.0
        self._extend()

    def _extend(self) -> None:
        raise NotImplementedError

    def _append(self, xs, ys, ks, v) -> None:
        self.px.extend(xs)
        self.py.extend(ys)
        self.pk.extend(ks)
        self.pv.extend([v] * len(xs))

    def start_heading(self) -> float:
        return math.atan2(self.py[1] - self.py[0], self.px[1] - self.px[0])

    def command(self, t, x, y, th):
        while len(self.px) - self.j < 200:
            self._extend()
        if self.j > 4000:  # forget the driven part of the path (bounded memory in endless runs)
            for lst in (self.px, self.py, self.pk, self.pv):
                del lst[: self.j - 100]
            self.j = 100
        px, py = self.px, self.py
        # Nearest point, searched only a little ahead of the last one (the path crosses itself).
        best, bj = math.inf, self.j
        for k in range(self.j, min(self.j + 20, len(px))):
            d = (px[k] - x) ** 2 + (py[k] - y) ** 2
            if d < best:
                best, bj = d, k
        self.j = bj
        kmax = max(abs(k) for k in self.pk[bj : bj + 16])
        v = min(self.pv[bj], 0.9 * self.wmax / kmax if kmax > 1e-6 else math.inf)
        look = min(0.25 + 0.6 * v, 0.5, 1.0 / kmax if kmax > 1e-6 else math.inf)
        k = bj
        while k < len(px) - 1 and (px[k] - x) ** 2 + (py[k] - y) ** 2 < look * look:
            k += 1
        dx, dy = px[k] - x, py[k] - y
        dist = math.hypot(dx, dy)
        alpha = se2.wrap_scalar(math.atan2(dy, dx) - th)
        if abs(alpha) > math.pi / 2:
            v, w = 0.0, math.copysign(self.wmax, alpha)  # path behind: turn in place first
        else:
            w = 2.0 * v * math.sin(alpha) / max(dist, 1e-3)
            if abs(w) > self.wmax:
                v *= self.wmax / abs(w)
                w = math.copysign(self.wmax, w)
        self.vc += _clip(v - self.vc, self.ACCEL * DT)
        # Keep the commanded curvature when the speed ramp holds v back.
        w = w * self.vc / v if v > 1e-6 else w
        return self.vc, w


class _Round(_PathFollower):
    """Test A: tangent-continuous circles of random radii (0.35–2 m) in both directions."""

    _prev: tuple[float, float]  # (radius, direction) of the last circle, set by each _extend

    def _fits(self, cx: float, cy: float, r: float) -> bool:
        m = self.p.wall_margin
        return cx - r >= m and cy - r >= m and cx + r <= self.W - m and cy + r <= self.H - m

    def _extend(self):
        r = self.rng
        if not self.px:
            x0, y0 = self.p.start_xy
            h = float(r.uniform(-math.pi, math.pi))
            prev = None
        else:
            x0, y0, h = self.px[-1], self.py[-1], self.end_heading
            prev = self._prev
        rad = float(math.exp(r.uniform(math.log(0.35), math.log(2.0))))
        direction = float(r.choice((-1.0, 1.0)))
        laps = r.uniform(1.0, 2.5)
        v_nom = r.uniform(0.2, self.vmax)
        lead_len = float(r.uniform(0.5, 3.0)) if prev is not None and r.uniform() < 0.5 else 0.0

        def centre(bx: float, by: float, rr: float, dd: float) -> tuple[float, float]:
            return bx - dd * rr * math.sin(h), by + dd * rr * math.cos(h)

        def find_circle(bx, by):
            """Largest radius ≤ rad (≥ 0.3 m), preferring the drawn direction, whose circle fits."""
            rr = rad
            while rr >= 0.3:
                for dd in (direction, -direction):
                    if self._fits(*centre(bx, by, rr, dd), rr):
                        return rr, dd
                rr *= 0.8
            return None

        # Half of the circles start after a straight run along the current heading (tangent-
        # continuous), so that they wander over the whole room and its floors.
        lead = []
        if lead_len > 0.0:
            free = _ray_to_wall(x0, y0, h, self.W, self.H) - self.p.wall_margin - 0.5
            nl = int(min(lead_len, free) / self.DS)
            lead = [(x0 + math.cos(h) * self.DS * i, y0 + math.sin(h) * self.DS * i) for i in range(1, nl + 1)]
        chosen = find_circle(*lead[-1]) if lead else None
        if chosen is None:
            lead = []
            chosen = find_circle(x0, y0)
        if chosen is None:
            # A circle on the same side as the previous one, no larger, lies inside it: always fits.
            chosen = (min(rad, prev[0]), prev[1]) if prev is not None else (0.35, direction)
        if lead:
            self._append([q[0] for q in lead], [q[1] for q in lead], [0.0] * len(lead), v_nom)
            x0, y0 = lead[-1]
        rad, direction = chosen
        cx, cy = centre(x0, y0, rad, direction)
        phi0 = math.atan2(y0 - cy, x0 - cx)
        total = laps * TWO_PI
        n = max(int(rad * total / self.DS), 2)
        xs, ys = [], []
        for i in range(1, n + 1):
            phi = phi0 + direction * total * i / n
            xs.append(cx + rad * math.cos(phi))
            ys.append(cy + rad * math.sin(phi))
        if not self.px:
            xs.insert(0, x0)
            ys.insert(0, y0)
        self._append(xs, ys, [direction / rad] * len(xs), v_nom)
        self.end_heading = h + direction * total
        self._prev = (rad, direction)


class _Infinite(_PathFollower):
    """Test B: figure-eights (lemniscates of Gerono) of random size through the room centre."""

    def _extend(self):
        r = self.rng
        cx, cy = self.W / 2, self.H / 2
        m = self.p.wall_margin
        a = r.uniform(1.6, cx - m - 0.3)  # half-length along x
        b = r.uniform(1.6, 2.0 * (cy - m - 0.3))  # y half-extent is b/2
        sgn = float(r.choice((-1.0, 1.0)))  # which lobe is driven clockwise
        v_nom = r.uniform(0.22, self.vmax)
        # Dense parameter samples, then resampled to even arc length.
        tt = np.linspace(0.0, TWO_PI, 4000)
        x = cx + a * np.sin(tt)
        y = cy + sgn * b * np.sin(tt) * np.cos(tt)
        dx, dy = a * np.cos(tt), sgn * b * np.cos(2 * tt)
        ddx, ddy = -a * np.sin(tt), -2.0 * sgn * b * np.sin(2 * tt)
        kappa = (dx * ddy - dy * ddx) / np.maximum((dx * dx + dy * dy) ** 1.5, 1e-12)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        si = np.arange(0.0 if not self.px else self.DS, s[-1], self.DS)
        self._append(
            np.interp(si, s, x).tolist(), np.interp(si, s, y).tolist(), np.interp(si, s, kappa).tolist(), v_nom
        )


class _Irregular(_Profile):
    """Test C: step commands — hard brakings, strong accelerations, spins in place, zig-zags."""

    def __init__(self, p, rng):
        super().__init__(p, rng)
        self.queue: list[tuple] = []
        self.step: tuple | None = None
        self.step_end = 0.0
        self.vc = self.wc = 0.0

    def _clear_ahead(self, x, y, th, need):
        return _ray_to_wall(x, y, th, self.W, self.H) - self.p.wall_margin >= need

    def _plan(self, x, y, th):
        r = self.rng
        kind = ("dash", "spin", "zigzag", "tight", "reverse", "stopgo")[
            int(r.choice(6, p=(0.25, 0.2, 0.2, 0.15, 0.1, 0.1)))
        ]
        q = []
        sw = lambda lo: float(r.choice((-1.0, 1.0))) * r.uniform(lo, self.wmax)  # noqa: E731
        if kind in ("dash", "zigzag", "stopgo") and not self._clear_ahead(x, y, th, 2.0):
            q.append(("face", 0.0, sw(0.6), 8.0))
        if kind == "dash":
            v = r.uniform(0.3, self.vmax)
            q += [("const", v, 0.0, r.uniform(1.0, 2.0) / v), ("const", 0.0, 0.0, r.uniform(0.5, 1.5))]
        elif kind == "spin":
            q += [("const", 0.0, sw(0.5), r.uniform(1.5, 5.0)), ("const", 0.0, 0.0, r.uniform(0.3, 1.0))]
        elif kind == "zigzag":
            v, w = r.uniform(0.2, 0.35), sw(0.5)
            for _ in range(int(r.integers(3, 8))):
                q.append(("const", v, w, r.uniform(0.5, 1.2)))
                w = -math.copysign(r.uniform(0.5, self.wmax), w)
            q.append(("const", 0.0, 0.0, 0.5))
        elif kind == "tight":
            q += [
                ("const", r.uniform(0.25, self.vmax), sw(0.8 * self.wmax), r.uniform(2.0, 5.0)),
                ("const", 0.0, 0.0, 0.5),
            ]
        elif kind == "reverse":
            if _ray_to_wall(x, y, th + math.pi, self.W, self.H) - self.p.wall_margin >= 1.0:
                q += [("const", -r.uniform(0.2, 0.3), 0.0, r.uniform(0.8, 1.5)), ("const", 0.0, 0.0, 0.6)]
            else:
                q += [("const", 0.0, sw(0.5), r.uniform(1.0, 3.0)), ("const", 0.0, 0.0, 0.5)]
        else:  # stop-and-go
            for _ in range(int(r.integers(3, 5))):
                q += [
                    ("const", self.vmax * r.uniform(0.8, 1.0), 0.0, r.uniform(0.4, 0.8)),
                    ("const", 0.0, 0.0, r.uniform(0.3, 0.6)),
                ]
        self.queue = q

    def command(self, t, x, y, th):
        step = self.step
        moving = step is not None and step[0] == "const" and abs(step[1]) > 0.05
        if step is not None and moving and self._heading_into_wall(x, y, th, step[1], 0.8):
            # Hard stop, then spin to face the room centre (itself a turn in place).
            self.queue = [("const", 0.0, 0.0, 0.5), ("face", 0.0, self.wmax, 8.0)]
            self.step, self.step_end = None, t
        if self.step is not None and self.step[0] == "face":
            err = self._centre_error(x, y, th)
            if abs(err) < 0.2:
                self.step_end = t
            else:
                self.wc = math.copysign(abs(self.step[2]), err)
        if self.step is None or t >= self.step_end:
            if not self.queue:
                self._plan(x, y, th)
            self.step = self.queue.pop(0)
            self.step_end = t + self.step[3]
            kind, v, w, _ = self.step
            if kind == "face":
                self.vc, self.wc = 0.0, math.copysign(abs(w), self._centre_error(x, y, th))
            else:
                self.vc, self.wc = v, w
        return self.vc, self.wc


_PROFILE_CLASSES = {
    "teleop": _Teleop,
    "round": _Round,
    "infinite": _Infinite,
    "irregular": _Irregular,
    "session": _Session,
}


# ----------------------------------------------------------------------------------------------
# The simulator
# ----------------------------------------------------------------------------------------------


class JackalSimulator:
    """Stateful simulator: each run() continues where the previous one stopped."""

    def __init__(self, profile: str = "teleop", seed: int = 0, params: JackalParams | None = None):
        if profile not in PROFILES:
            raise ValueError(f"unknown profile {profile!r}; choose one of {PROFILES}")
        self.profile_name = profile
        self.seed = int(seed)
        self.p = p = params or JackalParams()
        # One generator per noise source, so chunking a run never changes its numbers.
        # "outage" comes last: spawned children depend only on their index, so it leaves the others unchanged.
        names = (
            "profile",
            "imu_noise",
            "imu_bias",
            "vibration",
            "encoder",
            "vio",
            "dropout",
            "init",
            "outage",
        )
        seqs = np.random.SeedSequence([self.seed, PROFILES.index(profile)]).spawn(len(names))
        self.rng = {n: np.random.Generator(np.random.PCG64(s)) for n, s in zip(names, seqs)}
        init = self.rng["init"]

        self.profile = _PROFILE_CLASSES[profile](p, self.rng["profile"])
        self.room_start = (float(p.start_xy[0]), float(p.start_xy[1]), float(self.profile.start_heading()))
        self._n = 0  # samples produced so far
        self._steps = p.steps_per_sample
        self._dt = 1.0 / p.physics_rate_hz
        self._r_l = p.wheel_radius_true * (1.0 - 0.5 * p.wheel_radius_asymmetry)
        self._r_r = p.wheel_radius_true * (1.0 + 0.5 * p.wheel_radius_asymmetry)
        self._patches: list[tuple[Floor, tuple[float, float, float, float]]] = []
        for f in p.floor_patches:
            if f.rect is None:
                raise ValueError(f"floor patch {f.name!r} has no rectangle")
            self._patches.append((f, f.rect))

        # Dynamic state (plain floats): pose in the room (θ unwrapped), references, wheels, body.
        x, y, th = self.room_start
        self.s = dict(
            x=x, y=y, th=th, v_ref=0.0, w_ref=0.0, om_l=0.0, om_r=0.0, vg_l=0.0, vg_r=0.0, vy=0.0, ph_l=0.0, ph_r=0.0
        )
        # Post-processing state, carried across chunks.
        tick = TWO_PI / p.encoder_ticks_per_rev
        self._enc_phase = init.uniform(0.0, tick, size=2)  # where the wheels sit between ticks
        self._ticks0 = np.floor(self._enc_phase / tick)
        self._tick_hist = np.repeat(self._ticks0[None, :], self._steps, axis=0)  # last window of tick counts
        self._prev_twist = np.zeros(3)  # (vx, vy, ω) before the chunk
        self._prev_att = np.zeros(2)  # (roll, pitch) before the chunk
        self._tilt_zi = np.zeros((2, 1))
        self._vib_zi = np.zeros((3, 1))
        self._acc_bias = init.normal(0.0, p.acc_bias_std, size=3)
        self._gyro_bias = init.normal(0.0, p.gyro_bias_std, size=3)
        self._gyro_sens = p.gyro_sensitivity()
        self._vio_scale = 1.0 + init.normal(0.0, p.vio_scale_std)
        self._vio_drift = np.zeros(3)  # (bx, by, ψ)
        self._prev_truth_xy = np.zeros(2)
        self._last_label = np.zeros(3)
        self._dropouts: list[tuple[float, float]] = []  # (start, end), generated ahead
        self._next_dropout = p.vio_first_dropout_after + self._draw_gap()
        self._outages: list[tuple[float, float]] = [(a, a + d) for a, d in p.vio_outages]  # (start, end)
        self._next_outage = (
            p.vio_outage_first_after + float(self.rng["outage"].exponential(1.0 / p.vio_outage_rate))
            if p.vio_outage_rate > 0
            else math.inf
        )
        log.debug("simulator %s seed %d: start %s", profile, seed, self.room_start)

    # ------------------------------------------------------------------------------------------
    def _draw_gap(self) -> float:
        rate = self.p.vio_dropout_rate
        return float(self.rng["dropout"].exponential(1.0 / rate)) if rate > 0 else math.inf

    def _floor_at(self, x: float, y: float):
        """Blended floor parameters at (x, y) and the index of the dominant floor."""
        p = self.p
        f0 = p.floor_default
        b = p.floor_blend
        chi, cx, mu, ks, xi, vib = f0.chi, f0.slip_stiffness, f0.mu, f0.lateral_skid, f0.x_icr, f0.vibration
        idx, wbest = 0, 0.5
        for i, (f, (x0, y0, x1, y1)) in enumerate(self._patches, start=1):
            wx = min(max((x - x0) / b + 0.5, 0.0), 1.0) * min(max((x1 - x) / b + 0.5, 0.0), 1.0)
            if wx == 0.0:
                continue
            w = wx * min(max((y - y0) / b + 0.5, 0.0), 1.0) * min(max((y1 - y) / b + 0.5, 0.0), 1.0)
            if w == 0.0:
                continue
            chi += w * (f.chi - f0.chi)
            cx += w * (f.slip_stiffness - f0.slip_stiffness)
            mu += w * (f.mu - f0.mu)
            ks += w * (f.lateral_skid - f0.lateral_skid)
            xi += w * (f.x_icr - f0.x_icr)
            vib += w * (f.vibration - f0.vibration)
            if w > wbest:
                idx, wbest = i, w
        return chi, cx, mu, ks, xi, vib, idx

    # ------------------------------------------------------------------------------------------
    def _physics(self, n: int):
        """Runs n samples × steps of the dynamics; returns per-step and per-sample arrays."""
        p, s = self.p, self.s
        dt, steps = self._dt, self._steps
        g = p.gravity
        r_nom, r_l, r_r = p.wheel_radius_nominal, self._r_l, self._r_r
        half_track_nom = 0.5 * p.track_nominal
        B = p.track_geometric
        dv_max, dw_max = p.accel_max * dt, p.yaw_accel_max * dt
        k_motor = dt / (p.motor_tau + dt)  # implicit Euler of the first-order wheel loop
        k_lat = dt / (p.lateral_skid_tau + dt)
        v0, k_spin = p.slip_speed_floor, p.spin_chi_gain
        vlim, wlim = p.v_max, p.w_max
        cos, sin = math.cos, math.sin

        x, y, th = s["x"], s["y"], s["th"]
        v_ref, w_ref, om_l, om_r = s["v_ref"], s["w_ref"], s["om_l"], s["om_r"]
        vg_l, vg_r, vy, ph_l, ph_r = s["vg_l"], s["vg_r"], s["vy"], s["ph_l"], s["ph_r"]

        m = n * steps
        X, Y, TH, VX, VY, W, PL, PR = ([0.0] * m for _ in range(8))
        cmd = np.zeros((n, 2))
        floor_idx = np.zeros(n, dtype=np.int8)
        vib = np.zeros(n)
        k = 0
        for i in range(n):
            gi = self._n + i  # global sample index
            if gi == 0:
                vc = wc = 0.0  # sample 0 is the rest interval before t = 0
            else:
                vc, wc = self.profile.command((gi - 1) * DT, x, y, th)
                # The controller's velocity limits (plain floats: numpy scalars would slow the loop).
                vc, wc = _clip(float(vc), vlim), _clip(float(wc), wlim)
            cmd[i, 0], cmd[i, 1] = vc, wc
            chi_f, c_x, mu, k_skid, x_icr, vib[i], floor_idx[i] = self._floor_at(x, y)
            inv_gcx = 1.0 / (g * c_x)
            dvg_max = mu * g * dt
            for _ in range(steps):
                # Base acceleration limits on the commanded twist (clips inlined: hot loop).
                d = vc - v_ref
                v_ref += dv_max if d > dv_max else (-dv_max if d < -dv_max else d)
                d = wc - w_ref
                w_ref += dw_max if d > dw_max else (-dw_max if d < -dw_max else d)
                # Stock diff-drive controller: wheel targets from the nominal calibration.
                om_l += ((v_ref - w_ref * half_track_nom) / r_nom - om_l) * k_motor
                om_r += ((v_ref + w_ref * half_track_nom) / r_nom - om_r) * k_motor
                vw_l, vw_r = om_l * r_l, om_r * r_r  # wheel surface speeds (true radius)
                # Longitudinal slip: the ground speed of each side lags its wheel speed by the slip
                # needed to transmit the traction force (slip ratio = a / (g·C_x)), limited by μ·g.
                a_l, a_r = abs(vg_l), abs(vg_r)
                tau_l = (a_l if a_l > v0 else v0) * inv_gcx
                tau_r = (a_r if a_r > v0 else v0) * inv_gcx
                d = (vw_l - vg_l) * dt / (tau_l + dt)
                vg_l += dvg_max if d > dvg_max else (-dvg_max if d < -dvg_max else d)
                d = (vw_r - vg_r) * dt / (tau_r + dt)
                vg_r += dvg_max if d > dvg_max else (-dvg_max if d < -dvg_max else d)
                # ICR kinematics (Mandow et al. 2007): effective track χ·B, χ larger in spins.
                diff = vg_r - vg_l
                tot = abs(vg_r) + abs(vg_l)
                rho = abs(diff) / tot if tot > 1e-9 else 0.0
                w = diff / (chi_f * (1.0 + k_spin * rho * rho) * B)
                vx = 0.5 * (vg_r + vg_l)
                # Lateral skid: outward sliding with centripetal demand, plus the ICR's forward offset.
                vy += (-(k_skid * vx + x_icr) * w - vy) * k_lat
                thm = th + 0.5 * w * dt
                c, sn = cos(thm), sin(thm)
                x += (vx * c - vy * sn) * dt
                y += (vx * sn + vy * c) * dt
                th += w * dt
                ph_l += om_l * dt
                ph_r += om_r * dt
                X[k], Y[k], TH[k], VX[k], VY[k], W[k], PL[k], PR[k] = x, y, th, vx, vy, w, ph_l, ph_r
                k += 1
        s.update(
            x=x,
            y=y,
            th=th,
            v_ref=v_ref,
            w_ref=w_ref,
            om_l=om_l,
            om_r=om_r,
            vg_l=vg_l,
            vg_r=vg_r,
            vy=vy,
            ph_l=ph_l,
            ph_r=ph_r,
        )
        steps_arr = np.array([X, Y, TH, VX, VY, W, PL, PR]).T
        return steps_arr, cmd, floor_idx, vib

    # ------------------------------------------------------------------------------------------
    def _imu(self, vx, vy, w, vib_step):
        """Specific force and angular rate at the physics rate, measured (M, 3) each."""
        p = self.p
        dt, g, m = self._dt, p.gravity, len(vx)
        pvx, pvy, _ = self._prev_twist
        ax = np.diff(vx, prepend=pvx) / dt - w * vy  # body-frame acceleration: v̇ + ω × v
        ay = np.diff(vy, prepend=pvy) / dt + w * vx
        # Tyre-compliance tilt (first-order lag) + floor vibration (AR(1), scaled by speed).
        a_t = dt / (p.tilt_tau + dt)
        tilt_in = np.stack([p.roll_per_accel * ay, -p.pitch_per_accel * ax])
        tilt, self._tilt_zi = lfilter([a_t], [1.0, a_t - 1.0], tilt_in, axis=1, zi=self._tilt_zi)
        a_v = math.exp(-dt / p.vibration_tau)
        e = self.rng["vibration"].standard_normal((m, 3)).T
        ar, self._vib_zi = lfilter([math.sqrt(1.0 - a_v * a_v)], [1.0, -a_v], e, axis=1, zi=self._vib_zi)
        speed = np.abs(vx) + 0.5 * p.track_geometric * np.abs(w)  # mean track speed ≈ scrubbing speed
        amp = vib_step * (speed / 0.4)
        roll = tilt[0] + amp * ar[0]
        pitch = tilt[1] + amp * ar[1]
        gyro = np.empty((m, 3))
        gyro[:, 0] = np.diff(roll, prepend=self._prev_att[0]) / dt
        gyro[:, 1] = np.diff(pitch, prepend=self._prev_att[1]) / dt
        gyro[:, 2] = w
        acc = np.empty((m, 3))
        sp, cp = np.sin(pitch), np.cos(pitch)
        acc[:, 0] = ax - g * sp
        acc[:, 1] = ay + g * np.sin(roll) * cp
        acc[:, 2] = g * np.cos(roll) * cp + p.vibration_az_gain * amp * ar[2]
        self._prev_twist = np.array([vx[-1], vy[-1], w[-1]])
        self._prev_att = np.array([roll[-1], pitch[-1]])
        # Slowly drifting biases (random walks) and white noise.
        rb, rn = self.rng["imu_bias"], self.rng["imu_noise"]
        sq = math.sqrt(dt)
        walk = rb.standard_normal((m, 6)) * sq
        acc_b = _walk(self._acc_bias, walk[:, :3] * p.acc_bias_walk)
        gyro_b = _walk(self._gyro_bias, walk[:, 3:] * p.gyro_bias_walk)
        self._acc_bias, self._gyro_bias = acc_b[-1].copy(), gyro_b[-1].copy()
        noise = rn.standard_normal((m, 6)) / sq
        acc = acc + acc_b + noise[:, :3] * p.acc_noise_density
        gyro = gyro @ self._gyro_sens.T + gyro_b + noise[:, 3:] * p.gyro_noise_density
        return acc, gyro

    def _encoders(self, ph):
        """Tick-quantised wheel angles and 40 ms tick-difference speeds at the physics rate, (M, 2)."""
        p = self.p
        tick = TWO_PI / p.encoder_ticks_per_rev
        ticks = np.floor((ph + self._enc_phase) / tick)
        hist = np.concatenate([self._tick_hist, ticks])
        self._tick_hist = hist[-self._steps :]
        window = self._steps * self._dt  # = DT
        jitter = 1.0 + self.rng["encoder"].standard_normal(ticks.shape) * (p.encoder_timing_jitter / window)
        speed = (hist[self._steps :] - hist[: -self._steps]) * tick * p.wheel_radius_nominal / (window * jitter)
        angle = (ticks - self._ticks0) * tick
        return speed, angle

    def _vio(self, truth, t):
        """VIO labels (N, 3) and validity (N,) from the true start-frame poses at the sample times."""
        p = self.p
        n = len(truth)
        r = self.rng["vio"]
        z = r.standard_normal((n, 6))
        xy = truth[:, :2]
        ds = np.linalg.norm(np.diff(xy, axis=0, prepend=self._prev_truth_xy[None, :]), axis=1)
        self._prev_truth_xy = xy[-1].copy()
        sq = np.sqrt(ds)
        drift = _walk(
            self._vio_drift,
            np.stack(
                [z[:, 0] * p.vio_pos_walk * sq, z[:, 1] * p.vio_pos_walk * sq, z[:, 2] * p.vio_yaw_walk * sq], axis=1
            ),
        )
        self._vio_drift = drift[-1].copy()
        psi = drift[:, 2]
        c, s = np.cos(psi), np.sin(psi)
        sx, sy = self._vio_scale * xy[:, 0], self._vio_scale * xy[:, 1]
        label = np.empty((n, 3))
        label[:, 0] = c * sx - s * sy + drift[:, 0] + p.vio_pos_noise * z[:, 3]
        label[:, 1] = s * sx + c * sy + drift[:, 1] + p.vio_pos_noise * z[:, 4]
        label[:, 2] = se2.wrap(truth[:, 2] + psi + p.vio_yaw_noise * z[:, 5])
        # Dropouts: a Poisson process of intervals, generated ahead of time.
        t_end = t[-1]
        while self._next_dropout <= t_end + DT:
            start = self._next_dropout
            end = start + float(self.rng["dropout"].uniform(p.vio_dropout_min, p.vio_dropout_max))
            self._dropouts.append((start, end))
            self._next_dropout = end + self._draw_gap()
        valid = np.ones(n, dtype=bool)
        for start, end in self._dropouts:
            valid[(t >= start) & (t < end)] = False
        self._dropouts = [d for d in self._dropouts if d[1] > t_end]
        # Long outages (dark rooms): scheduled ones and a Poisson process of their own.
        r = self.rng["outage"]
        while self._next_outage <= t_end + DT:
            start = self._next_outage
            end = start + float(r.uniform(p.vio_outage_min, p.vio_outage_max))
            self._outages.append((start, end))
            self._next_outage = end + float(r.exponential(1.0 / p.vio_outage_rate))
        for start, end in self._outages:
            valid[(t >= start) & (t < end)] = False
        self._outages = [d for d in self._outages if d[1] > t_end]
        # During a dropout the consumer sees no new pose: hold the last valid one.
        idx = np.where(valid, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        held = np.where(idx[:, None] >= 0, label[np.maximum(idx, 0)], self._last_label[None, :])
        if valid.any():
            self._last_label = label[np.flatnonzero(valid)[-1]].copy()
        return held, valid

    # ------------------------------------------------------------------------------------------
    def run(self, duration_s: float, raw: bool = False) -> SimTrace:
        """Simulates the next duration_s seconds (rounded to whole 40 ms samples)."""
        n = int(round(duration_s / DT))
        steps = self._steps
        gi = self._n + np.arange(n)
        t = gi * DT
        info = dict(profile=self.profile_name, seed=self.seed, version=SIMULATOR_VERSION, room_start=self.room_start)
        if n <= 0:
            e3 = np.zeros((0, 3))
            return SimTrace(
                t=t.astype(float),
                u=np.zeros((0, N_CHANNELS)),
                label=e3,
                label_valid=np.zeros(0, bool),
                truth=e3,
                truth_room=e3,
                twist=e3,
                cmd=np.zeros((0, 2)),
                floor=np.zeros(0, np.int8),
                info=info,
            )
        st, cmd, floor_idx, vib = self._physics(n)
        x, y, th, vx, vy, w, ph_l, ph_r = st.T
        acc, gyro = self._imu(vx, vy, w, np.repeat(vib, steps))
        wheel_speed, wheel_angle = self._encoders(np.stack([ph_l, ph_r], axis=1))

        last = slice(steps - 1, None, steps)  # the physics step that ends each sample interval
        u = np.empty((n, N_CHANNELS))
        u[:, 0:2] = wheel_speed[last]  # tick difference over exactly the sample interval
        u[:, 2:5] = acc.reshape(n, steps, 3).mean(axis=1)
        u[:, 5:8] = gyro.reshape(n, steps, 3).mean(axis=1)

        room = np.stack([x, y, th], axis=1)
        truth_room = room[last].copy()
        truth = se2.relative(np.array(self.room_start), truth_room)
        truth_room[:, 2] = se2.wrap(truth_room[:, 2])
        label, valid = self._vio(truth, t)

        raw_streams = None
        if raw:
            k = self._n * steps + np.arange(n * steps)
            raw_streams = RawStreams(
                t=(k + 1) * self._dt - DT,
                pose=se2.relative(np.array(self.room_start), room),
                twist=np.stack([vx, vy, w], axis=1),
                wheel_speed=wheel_speed,
                wheel_angle=wheel_angle,
                imu_acc=acc,
                imu_gyro=gyro,
            )
        self._n += n
        return SimTrace(
            t=t,
            u=u,
            label=label,
            label_valid=valid,
            truth=truth,
            truth_room=truth_room,
            twist=np.stack([vx, vy, w], axis=1)[last],
            cmd=cmd,
            floor=floor_idx,
            raw=raw_streams,
            info=info,
        )


# ----------------------------------------------------------------------------------------------
# Convenience functions
# ----------------------------------------------------------------------------------------------


def simulate(
    profile: str, duration_s: float, seed: int = 0, params: JackalParams | None = None, raw: bool = False
) -> SimTrace:
    """One run of duration_s seconds from rest (same arguments → bit-identical output)."""
    return JackalSimulator(profile, seed, params).run(duration_s, raw=raw)


def wheel_odometry(
    u: np.ndarray, params: JackalParams | None = None, start: Sequence[float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """Raw wheel odometry with the stock calibration, as the robot's diff-drive controller computes it.

    u: (N, ≥2) samples whose first two columns are (v_l, v_r) [m/s] (encoder speed × nominal radius).
    Returns (N, 3) poses: pose[i] = pose[i-1] ⊞ δ(u[i]) with pose[-1] = start (common/odometry/se2.integrate
    of the robot description's wheel_deltas). With the simulator's timing (u[i] covers (t_{i-1}, t_i]),
    pose[i] is the estimate at t_i and compares directly with truth[i].
    """
    p = params or JackalParams()
    u = np.asarray(u, dtype=float)
    return se2.integrate(start, p.robot.wheel_deltas(u[:, 0], u[:, 1]))[1:]


def odometry_end_error(trace: SimTrace, params: JackalParams | None = None) -> tuple[float, float]:
    """(position error [m], |heading error| [rad]) of raw wheel odometry at the end of a trace."""
    est = wheel_odometry(trace.u, params)
    e = trace.truth[-1] - est[-1]
    return float(np.hypot(e[0], e[1])), float(abs(se2.wrap_scalar(float(e[2]))))


def drift_table(
    profiles: Sequence[str] = PROFILES,
    seeds: Sequence[int] = (0, 1, 2),
    duration_s: float = 60.0,
    params: JackalParams | None = None,
) -> list[dict]:
    """Raw wheel-odometry end errors per profile and seed (the table in docs/simulator.md)."""
    rows = []
    for prof in profiles:
        for seed in seeds:
            tr = simulate(prof, duration_s, seed, params)
            pos, head = odometry_end_error(tr, params)
            dist = float(np.sum(np.linalg.norm(np.diff(tr.truth[:, :2], axis=0), axis=1)))
            rows.append(dict(profile=prof, seed=seed, distance_m=dist, pos_err_m=pos, heading_err_rad=head))
    return rows


def _main() -> None:  # python -m odomlearn.common.sim.simulator: prints the drift table
    import time

    t0 = time.perf_counter()
    for r in drift_table():
        print(
            f"{r['profile']:>10} seed {r['seed']}: {r['distance_m']:6.1f} m driven, "
            f"pos err {r['pos_err_m']:.3f} m, heading err {math.degrees(r['heading_err_rad']):5.1f} deg"
        )
    print(f"({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    _main()
