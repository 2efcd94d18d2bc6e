"""GNSS labels (sensor_msgs/NavSatFix): east-north metres, the track's heading, and what cannot teach.

The unit tests drive common/io/gnss.GnssTrack with fixes on known paths; the bag tests import a
simulated recording whose labels are an RTK receiver's fixes of an antenna 0.15 m ahead of
base_link (common/sim/example_bag.py, defect "gnss-labels") and compare the labels with the
simulator's truth; a plain GPS's metre-class fixes are refused by the label check, and the
evaluation says so in one line.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from odomlearn.common.io.gnss import GnssTrack, tangent_plane
from odomlearn.common.odometry import se2
from odomlearn.common.sim.example_bag import DEFECTS, EXAMPLE_LABEL_EXTRINSIC, Quirks, make_example_bag

LAT0, LON0 = 43.56, 1.469


def _fixes(track: GnssTrack, t_s, e, n, v=1.0, w=0.0, status=0, sigma=None):
    """Feeds east/north [m] about (LAT0, LON0) as fixes, with the wheels at (v, w); returns the labels."""
    m_lat, m_lon = tangent_plane(LAT0)
    out = []
    for t, x, y in zip(t_s, e, n):
        lat, lon = LAT0 + math.degrees(y / m_lat), LON0 + math.degrees(x / m_lon)
        lab = track.add(int(round(t * 1e9)), lat, lon, status, sigma, v, w)
        if lab is not None:
            out.append((lab[0] * 1e-9, lab[1]))
    return out


def test_tangent_plane_matches_the_ellipsoid():
    # WGS-84 curvature: a degree of latitude is 110,574 m at the equator and 111,694 m at the poles, a
    # degree of longitude 111,320 m at the equator (local radii: a(1 − e²), a / sqrt(1 − e²), a).
    m_lat, m_lon = tangent_plane(0.0)
    assert math.radians(1) * m_lat == pytest.approx(110_574, abs=1.0)
    assert math.radians(1) * m_lon == pytest.approx(111_320, abs=1.0)
    assert math.radians(1) * tangent_plane(89.999)[0] == pytest.approx(111_694, abs=1.0)


def test_heading_of_a_turn_is_the_tangent_at_the_fix_without_lag():
    """On a circle (1 m/s, radius 5 m) the symmetric chord is parallel to the tangent at the fix: the
    heading is exact to rounding, though the label leaves half a window late."""
    t = np.arange(0, 30, 0.2)
    r, w = 5.0, 0.2
    e, n = r * np.sin(w * t), r * (1 - np.cos(w * t))
    track = GnssTrack(half_window_s=1.0, min_chord_m=0.5)
    labels = _fixes(track, t, e, n, v=r * w, w=w)
    # All but fix 0 (nothing before it), fix 1 (its symmetric chord, 0.4 m, is under 0.5 m) and the
    # last 5 (pending: their later half never came).
    assert len(labels) == len(t) - 2 - 5
    for t_k, (x, _, h) in labels:
        assert abs(se2.wrap(h - w * t_k)) < 1e-6
        assert x == pytest.approx(r * math.sin(w * t_k), abs=1e-4)  # the tangent plane is exact at 5 m
    assert (track.stats.one_sided, track.stats.short_chord, track.stats.labelled) == (1, 1, len(labels))


def test_an_antenna_off_the_base_is_undone():
    """The base drives a circle (0.5 m/s, 0.25 rad/s); the antenna 0.4 m ahead and 0.2 m left moves
    on a wider circle, at an angle to the heading: the label's heading is the base's."""
    t = np.arange(0, 20, 0.2)
    v, w, xa, ya = 0.5, 0.25, 0.4, 0.2
    th = w * t
    bx, by = (v / w) * np.sin(th), (v / w) * (1 - np.cos(th))
    ax, ay = bx + xa * np.cos(th) - ya * np.sin(th), by + xa * np.sin(th) + ya * np.cos(th)
    labels = _fixes(GnssTrack(lever_arm=(xa, ya), min_chord_m=0.3), t, ax, ay, v=v, w=w)
    assert len(labels) > 80
    for t_k, (_, _, h) in labels:
        assert abs(se2.wrap(h - w * t_k)) < 1e-6


def test_standstill_no_fix_reversing_spinning_and_coarse_fixes():
    t = np.arange(0, 10, 0.2)
    still = GnssTrack()
    assert _fixes(still, t, np.full_like(t, 2.0), np.full_like(t, 1.0)) == []  # no heading at a standstill
    assert still.stats.short_chord > 30
    nofix = GnssTrack()
    assert _fixes(nofix, t, 0.5 * t, 0 * t, status=-1) == [] and nofix.stats.no_fix == len(t)
    for lat, lon in ((math.nan, 0.0), (91.0, 0.0), (0.0, math.inf)):
        assert nofix.add(0, lat, lon, 0, None, 1.0, 0.0) is None
    assert nofix.stats.no_fix == len(t) + 3
    spin = GnssTrack(lever_arm=(0.5, 0.0))  # turning on the spot: the antenna circles the base
    th = 1.0 * t
    assert _fixes(spin, t, 0.5 * np.cos(th), 0.5 * np.sin(th), v=0.0, w=1.0) == [] and spin.stats.turning > 30
    coarse = GnssTrack()  # a plain GPS (σ 1 m) at 1 m/s: ±1 s chords are 2 m, a 28 m chord is needed
    assert _fixes(coarse, t, 1.0 * t, 0 * t, sigma=1.0) == [] and coarse.stats.short_chord > 30
    rtk = GnssTrack()  # … an RTK fix (σ 1 cm) needs 0.28 m
    assert len(_fixes(rtk, t, 1.0 * t, 0 * t, sigma=0.01)) == len(t) - 1 - 5  # fix 1's 0.4 m chord is enough
    back = GnssTrack()
    labels = _fixes(back, t, -0.5 * t, 0 * t, v=-0.5)  # driving backwards towards −x: facing +x
    assert labels and all(abs(se2.wrap(h)) < 1e-9 for _, (_, _, h) in labels)
    assert back.stats.reversing == len(labels)


@pytest.fixture(scope="module")
def rtk_bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("gnss")
    return make_example_bag(root / "rtk", "mcap", 60.0, seed=3, profile="session", quirks=DEFECTS["gnss-labels"][0])


def test_rtk_fixes_import_as_labels_of_the_base(rtk_bag):
    """The imported labels are base_link's pose (the antenna's lever arm undone) within a few cm of the
    truth, relative to the first label as every label source is, and the checks pass."""
    from odomlearn.common.io import bags
    from odomlearn.common.odometry.robot import default_robot

    def import_with(extrinsic):
        tm = dict(rtk_bag.topic_map)  # a slow robot (0.14 m/s median): chords over ±2 s
        tm["labels"] = {**tm["labels"], "extrinsic": extrinsic, "gnss": {"half_window_s": 2.0}}
        fused, stats, _ = bags.import_bag(rtk_bag.path, bags.parse_topic_map(tm), default_robot())
        i = (fused.stamp_ns - rtk_bag.epoch_ns) // 40_000_000
        ok = fused.valid
        first = int(np.flatnonzero(ok)[0])
        truth = se2.relative(rtk_bag.trace.truth[i[first]], rtk_bag.trace.truth[i[ok]])
        return stats, ok, se2.relative(truth, fused.label[ok])

    stats, ok, err = import_with(list(EXAMPLE_LABEL_EXTRINSIC))
    assert stats.gnss is not None and stats.gnss.labelled > 50 and stats.gnss.no_fix == 0
    assert ok.sum() > 500, ok.sum()
    p95_xy = np.percentile(np.hypot(err[:, 0], err[:, 1]), 95)
    assert p95_xy < 0.05
    # A track's heading on a slow (0.16 m/s median), turning skid-steer: a few hundredths of a radian,
    # a few tenths at worst (the chord's curvature changes within ±2 s); the label check takes it from there.
    assert np.median(np.abs(err[:, 2])) < 0.05 and np.percentile(np.abs(err[:, 2]), 95) < 0.3
    # The antenna is 0.15 m ahead of base_link: taken for base_link, its positions are off by more.
    _, _, err0 = import_with([0.0, 0.0, 0.0])
    assert np.percentile(np.hypot(err0[:, 0], err0[:, 1]), 95) > 2 * p95_xy


def test_the_proposal_takes_a_navsatfix_when_nothing_else_labels(rtk_bag, tmp_path, capsys):
    from odomlearn.tools import bag_import

    assert bag_import.main([str(rtk_bag.path), "--propose"]) == 0
    out = capsys.readouterr().out
    proposed = yaml.safe_load(out)
    assert proposed["labels"]["topic"] == "/gps/fix"
    assert proposed["fusion"]["label_gap_s"] >= 0.6  # three periods of the 5 Hz receiver
    assert "GNSS receiver" in out


def test_a_plain_gps_cannot_teach_and_every_step_says_why(tmp_path, caplog):
    """Metre-class fixes: by their own covariance they give no heading at a robot's speeds, and the
    import says so. Forced to (labels.gnss.min_chord_m), their headings swing by tenths of a radian:
    the label check refuses them, nothing is learned, and the message names the check and its reasons."""
    import logging

    from odomlearn.common.io.fused import read_fused
    from odomlearn.common.learning.model import ModelConfig
    from odomlearn.common.learning.online import OnlineConfig
    from odomlearn.tools import bag_import
    from odomlearn.tools.evaluation.methods import NothingLearned, train_online

    ex = make_example_bag(tmp_path / "gps", "mcap", 60.0, seed=4, profile="session", quirks=Quirks(gnss_sigma_m=1.0))
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(ex.topic_map))
    with caplog.at_level(logging.INFO):
        assert (
            bag_import.main([str(ex.path), "--topic-map", str(tmp_path / "map.yaml"), "-o", str(tmp_path / "a.mcap")])
            == 0
        )
    line = next(r.getMessage() for r in caplog.records if "GNSS fixes" in r.getMessage())
    assert " 0 labelled" in line and "too short for the fixes' noise" in line, line
    forced = {**ex.topic_map, "labels": {**ex.topic_map["labels"], "gnss": {"min_chord_m": 0.3}}}
    (tmp_path / "forced.yaml").write_text(yaml.safe_dump(forced))
    out = tmp_path / "forced.mcap"
    assert (
        bag_import.main([str(ex.path), "--topic-map", str(tmp_path / "forced.yaml"), "-o", str(out), "--no-check"]) == 0
    )
    with pytest.raises(NothingLearned, match="the label check refused"):
        train_online(read_fused(str(out)), ModelConfig(), OnlineConfig(), progress=False)
