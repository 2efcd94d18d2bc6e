"""A recording cut by SIGKILL: `odomlearn record --recover` makes it readable by mcap's indexed reader
and by rosbags, keeping every complete record; the recorder closes a chunk at least every second, so
a cut loses at most that much."""

from __future__ import annotations

import shutil

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from odomlearn.common.io.fused import FUSED_TOPIC, read_fused
from odomlearn.common.io.recording import RecordingWriter
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, TOPICS
from odomlearn.services.recorder import node as recorder
from tests.test_recorder import fused, odom


def cut_recording(out, n: int) -> RecordingWriter:
    """A recording of n samples per stream, never closed (snapshot_file copies what a SIGKILL leaves)."""
    w = RecordingWriter(str(out), chunk_seconds=0.0)  # a chunk per flush, as in a long recording
    for i in range(n):
        w.write_fused(fused(i))
        for src in TOPICS:
            w.write_odometry(odom(src, i))
        if i % 10 == 9:
            w.flush()
    return w


def snapshot_file(w: RecordingWriter, dst, tail: int) -> None:
    """The bytes on disk now (the writer is never closed: a killed process), plus a torn record."""
    shutil.copy(w.path, dst)
    with open(dst, "ab") as f:
        f.write(b"\x06" + b"\x00" * tail)  # the start of a chunk record that never finished


def test_cut_file_is_unreadable_then_recovered(tmp_path):
    w = cut_recording(tmp_path / "live.mcap", 100)
    cut = tmp_path / "run.mcap"
    snapshot_file(w, cut, 50)
    with open(cut, "rb") as f, pytest.raises((McapError, ValueError, EOFError)):  # what a cut recording raised
        make_reader(f).get_summary()
    assert recorder.main(["--recover", str(cut)]) == 0
    assert (tmp_path / "run.mcap.cut").exists()
    with open(cut, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == {FUSED_TOPIC: 100, **{t: 100 for t in TOPICS.values()}}  # every flushed message kept
    assert [s.seq for s in read_fused(str(cut))] == list(range(100))


def test_cut_rosbag_folder_is_recovered_for_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader

    w = cut_recording(tmp_path / "live", 60)
    bag = tmp_path / "run"
    bag.mkdir()
    snapshot_file(w, bag / "run_0.mcap", 20)
    assert not (bag / "metadata.yaml").exists()  # written at close, which a SIGKILL never reaches
    assert recorder.main(["--recover", str(bag)]) == 0
    with AnyReader([bag]) as reader:
        assert {t: i.msgtype for t, i in reader.topics.items()} == {t: ODOMETRY_TYPE for t in TOPICS.values()}
        conns = [c for c in reader.connections if c.topic == TOPICS["ekf"]]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
    assert len(msgs) == 60


def test_a_finished_recording_is_left_alone(tmp_path, capsys):
    """--recover on a file that was closed properly changes nothing and leaves no .cut copy beside it."""
    for out in (tmp_path / "run.mcap", tmp_path / "run_bag"):
        w = cut_recording(out, 30)
        w.close()
        before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        assert recorder.main(["--recover", str(out)]) == 0
        assert "finished recording" in capsys.readouterr().out
        assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert not list(tmp_path.rglob("*.cut"))
    with pytest.raises(SystemExit) as stop:
        recorder.main(["--recover", str(tmp_path / "missing.mcap")])
    assert stop.value.code == 2 and "no such file or folder" in capsys.readouterr().err
