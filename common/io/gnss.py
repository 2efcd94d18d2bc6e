"""GNSS fixes (sensor_msgs/NavSatFix) as planar labels: east-north metres, heading from the track.

A fix has a position and no orientation. Its label is the antenna's position on a local tangent
plane (east = x, north = y: REP-103's ENU, right-handed) about the first usable fix, and the
heading of the chord between the fixes about ``half_window_s`` before and after it. For a path of
constant curvature that chord is parallel to the tangent at its middle, so a symmetric chord is the
heading at the fix itself, turning or not, with no lag; the label is emitted ``half_window_s`` late
(when its later fix has arrived). The chord is the *antenna's* direction of travel: an antenna at
(x_a, y_a) in base_link moves at (v − ω·y_a, ω·x_a) in the body frame, so the heading is the chord's
direction minus that vector's angle, from the wheels' v and ω at the fix (a robot driving backwards
gets π). Where that angle is large (turning on the spot, the antenna circling the base) the chord
says little about the heading: no label (``max_lever_angle``).

A chord too short for the receiver's noise gives no label either (a robot at a standstill or
crawling, where that noise is the heading): a label hole, as for any label source, never a guessed
heading. Too short is ``min_chord_m`` when given; else the length whose heading error is
``max_heading_sigma`` for the fixes' own reported σ (√2·σ / chord: a 1 cm RTK fix needs 0.28 m, a
1 m plain GPS 28 m, i.e. it gives no heading at a robot's speeds), and DEFAULT_CHORD_M for a
receiver that reports no covariance.

Fixes without a fix (status −1) or with impossible or non-finite coordinates are dropped and counted.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"
STATUS_NO_FIX = -1  # sensor_msgs/NavSatStatus.STATUS_NO_FIX
DEFAULT_CHORD_M = 0.5  # shortest chord for fixes without a covariance (COVARIANCE_TYPE_UNKNOWN)
MIN_CHORD_M = 0.2  # … and never shorter, whatever the receiver claims

# WGS-84 (NIMA TR8350.2, table 3.1): semi-major axis [m] and first eccentricity squared.
WGS84_A = 6_378_137.0
WGS84_E2 = 6.694_379_990_14e-3


def horizontal_sigma(covariance, covariance_type: int) -> float | None:
    """σ [m] of a fix's east/north position from its covariance (ENU, row-major 3×3); None when the
    receiver does not report one (COVARIANCE_TYPE_UNKNOWN) or it is not finite and positive."""
    if covariance_type <= 0:
        return None
    var = 0.5 * (float(covariance[0]) + float(covariance[4]))
    return math.sqrt(var) if math.isfinite(var) and var > 0 else None


def tangent_plane(lat0_deg: float) -> tuple[float, float]:
    """Metres per radian of latitude (meridional radius M) and of longitude (N·cos φ) at lat0."""
    phi = math.radians(lat0_deg)
    w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
    m = WGS84_A * (1.0 - WGS84_E2) / w**1.5
    n = WGS84_A / math.sqrt(w)
    return m, n * math.cos(phi)


@dataclass
class GnssStats:
    fixes: int = 0  # messages read
    no_fix: int = 0  # status −1, or coordinates off the globe or non-finite: dropped
    short_chord: int = 0  # no label: the chord about the fix was too short for the receiver's noise
    one_sided: int = 0  # no label: no fix about half_window_s on one side (a hole in the fixes)
    turning: int = 0  # no label: the antenna circled the base (lever-arm angle over max_lever_angle)
    reversing: int = 0  # labels of a robot driving backwards (heading = chord + π)
    labelled: int = 0  # labels emitted

    def line(self) -> str:
        return (
            f"labels: {self.fixes} GNSS fixes, {self.labelled} labelled with the track's heading "
            f"({self.reversing} reversing); none for {self.short_chord} (chord too short for the fixes' noise: "
            f"a standstill, a crawl or a coarse receiver), {self.turning} (turning on the spot), "
            f"{self.one_sided} (no fix on one side: a hole or the ends), {self.no_fix} without a fix"
        )


@dataclass(frozen=True)
class _Fix:
    t: int  # stamp [ns]
    e: float  # east [m]
    n: float  # north [m]
    sigma: float | None  # horizontal σ [m], None: not reported
    v: float  # the wheels' forward speed [m/s] when it arrived
    w: float  # … and yaw rate [rad/s]


class GnssTrack:
    """Fixes in, (stamp [ns], [east, north, heading]) labels of the antenna out, each half_window_s late."""

    def __init__(
        self,
        half_window_s: float = 1.0,
        min_chord_m: float | None = None,
        max_heading_sigma: float = 0.05,
        lever_arm: tuple[float, float] = (0.0, 0.0),
        max_lever_angle: float = 0.5,
    ) -> None:
        self.half_ns = int(round(half_window_s * 1e9))
        self.min_chord = min_chord_m
        self.max_heading_sigma = max_heading_sigma
        self.lever_arm = lever_arm
        self.max_lever_angle = max_lever_angle
        self._origin: tuple[float, float] | None = None  # (lat0, lon0) [deg]
        self._scale = (1.0, 1.0)
        self._fixes: collections.deque[_Fix] = collections.deque()
        self._next = 0  # index in _fixes of the oldest fix not yet labelled (or given up)
        self.stats = GnssStats()

    def add(
        self, t_ns: int, lat: float, lon: float, status: int, sigma_m: float | None, v: float, w: float
    ) -> tuple[int, np.ndarray] | None:
        """One fix (sigma_m: its horizontal σ, None when the receiver does not say; v, w: the wheels'
        latest forward speed and yaw rate); returns the label of the oldest pending fix whose later
        chord end has arrived."""
        self.stats.fixes += 1
        if status <= STATUS_NO_FIX or not (abs(lat) <= 90.0 and abs(lon) <= 180.0):  # NaN fails too
            self.stats.no_fix += 1
            return None
        if self._origin is None:
            self._origin = (lat, lon)
            self._scale = tangent_plane(lat)
        lat0, lon0 = self._origin
        e = math.radians(lon - lon0) * self._scale[1]
        n = math.radians(lat - lat0) * self._scale[0]
        self._fixes.append(_Fix(t_ns, e, n, sigma_m, v, w))
        return self._emit(t_ns)

    def _emit(self, t_new: int) -> tuple[int, np.ndarray] | None:
        fixes = self._fixes
        out = None
        # Every pending fix whose window has passed is decided now; a backlog only builds up behind a
        # hole in the fixes, and those fixes are one-sided anyway, so only the newest decided one can
        # carry a label (one label per message keeps the decoder's one-row-per-message contract).
        while self._next < len(fixes) and fixes[self._next].t + self.half_ns <= t_new:
            label = self._label(self._next)
            self._next += 1
            if label is not None:
                if out is not None:
                    self.stats.one_sided += 1  # a fix just before a hole: superseded
                out = label
        # Forget the fixes no pending fix's chord can reach.
        t_ref = fixes[self._next].t if self._next < len(fixes) else t_new
        while self._next > 0 and fixes[0].t < t_ref - self.half_ns:
            fixes.popleft()
            self._next -= 1
        self.stats.labelled += out is not None
        return out

    def _shortest(self, a: _Fix, b: _Fix) -> float:
        if self.min_chord is not None:
            return self.min_chord
        if a.sigma is None or b.sigma is None:
            return DEFAULT_CHORD_M
        return max(MIN_CHORD_M, math.hypot(a.sigma, b.sigma) / self.max_heading_sigma)

    def _label(self, k: int) -> tuple[int, np.ndarray] | None:
        fixes = list(self._fixes)
        f = fixes[k]
        before = [p for p in fixes[:k] if p.t >= f.t - self.half_ns]
        after = [q for q in fixes[k + 1 :] if q.t <= f.t + self.half_ns]
        if not before or not after:
            self.stats.one_sided += 1
            return None
        # The most symmetric chord, the longest of those: its direction is the tangent at its middle,
        # which must be the fix's time (within a quarter window), or a turn would tilt the heading.
        a, b = min(
            ((p, q) for p in before for q in after),
            key=lambda pq: (abs(pq[0].t + pq[1].t - 2 * f.t), pq[0].t - pq[1].t),
        )
        if abs((a.t + b.t) / 2 - f.t) > self.half_ns / 4:
            self.stats.one_sided += 1
            return None
        de, dn = b.e - a.e, b.n - a.n
        if math.hypot(de, dn) < self._shortest(a, b):
            self.stats.short_chord += 1
            return None
        # The antenna's velocity in the body frame: its angle is what the chord is off the heading.
        xa, ya = self.lever_arm
        vx, vy = f.v - f.w * ya, f.w * xa
        lever = math.atan2(vy, abs(vx))
        if abs(lever) > self.max_lever_angle:
            self.stats.turning += 1
            return None
        heading = math.atan2(dn, de) - math.atan2(vy, vx)
        self.stats.reversing += vx < 0
        return f.t, np.array([f.e, f.n, math.atan2(math.sin(heading), math.cos(heading))])
