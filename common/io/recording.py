"""The MCAP writer of `odomlearn record`: fused samples and the odometry streams in ONE file.

What `ros2 bag record -s mcap` writes, and what Foxglove and `ros2 bag info` expect: profile
``ros2``; per ROS type one ``ros2msg`` schema (common/ros2/msgs.py); channels with message encoding
``cdr`` and the ``offered_qos_profiles`` metadata the ros2 profile requires.

The fused samples use the format of common/io/fused.py (topic /odomlearn/fused, JSON messages, schema
odomlearn.FusedSample as JSON Schema), so read_fused() reads a recording like an imported file.
rosbags 0.11.9 cannot open an MCAP holding any JSON-Schema schema (its reader maps only ROS schema
encodings and raises KeyError 'jsonschema'), and reads ROS 2 MCAP only inside a rosbag2 folder
with metadata.yaml: a folder recording (see RecordingWriter) therefore writes the same JSON
messages without a schema record (``fused="schemaless"``), which rosbags, Foxglove and
read_fused() all accept.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, Literal

import yaml
from mcap.writer import CompressionType, Writer

from odomlearn.common.io.fused import METADATA_NAME, add_fused, register_fused_channel
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, QOS_PROFILE, TOPICS, msgdef, serialize_odometry
from odomlearn.common.wire.messages import FusedSample, Odometry

FusedSchema = Literal["jsonschema", "schemaless", "off"]


class RecordingWriter:
    """One MCAP file: the fused stream in the fused_io format plus nav_msgs/Odometry per source.

    ``output`` ending in ``.mcap`` is that file. Any other ``output`` is a rosbag2 folder, like
    ``ros2 bag record -o NAME``: NAME/NAME_0.mcap plus NAME/metadata.yaml (written on close) listing
    the CDR topics, which `ros2 bag info/play` and rosbags' AnyReader need. The fused channel
    defaults to its JSON Schema in a single file and to schemaless in a folder (rosbags cannot read
    a folder holding a JSON-Schema schema; see the module docstring).

    Chunks of chunk_size bytes (uncompressed) are zstd-compressed; flush() after every batch hands
    each finished chunk to the OS and closes a chunk at least every chunk_seconds, so a crash loses
    at most that much; recover() makes such a file (or folder) readable again.
    """

    def __init__(
        self,
        output: str,
        chunk_size: int = 256 * 1024,
        fused: FusedSchema | None = None,
        metadata: dict[str, str] | None = None,
        chunk_seconds: float = 1.0,
    ) -> None:
        self.chunk_seconds, self._chunk_at = chunk_seconds, time.monotonic()
        out = Path(output)
        self.bag_dir: Path | None = None
        if out.suffix == ".mcap":
            self.path = str(out)
        else:
            out.mkdir(parents=True, exist_ok=True)
            if (out / "metadata.yaml").exists() or any(out.glob("*.mcap")):
                raise FileExistsError(f"{out} already holds a recording")
            self.bag_dir = out
            self.path = str(out / f"{out.name}_0.mcap")
        if fused is None:
            fused = "jsonschema" if self.bag_dir is None else "schemaless"
        self.fused_mode = fused
        self._f = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        # Profile ros2: what ros2 bag record writes, and what rosbags requires to open the file.
        self._w.start(profile="ros2", library="odomlearn record")
        self._fused_ch = None
        if fused != "off":  # schemaless: JSON messages without a schema record (see module docstring)
            self._fused_ch = register_fused_channel(self._w, with_schema=fused == "jsonschema")
        odom_schema = self._w.register_schema(ODOMETRY_TYPE, "ros2msg", msgdef(ODOMETRY_TYPE).encode())
        self._odom_ch = {
            src: self._w.register_channel(topic, "cdr", odom_schema, metadata={"offered_qos_profiles": QOS_PROFILE})
            for src, topic in TOPICS.items()
        }
        if metadata:
            self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
        # "samples": the fused input stream; the odometry sources (one of them is "fused") by name
        self.counts = {"samples": 0, **{src: 0 for src in TOPICS}}
        self._t_min: int | None = None
        self._t_max: int | None = None
        self._closed = False

    def _times(self, t: int) -> None:
        self._t_min = t if self._t_min is None else min(self._t_min, t)
        self._t_max = t if self._t_max is None else max(self._t_max, t)

    def write_fused(self, s: FusedSample) -> None:
        if self._fused_ch is None:
            return
        add_fused(self._w, self._fused_ch, s)
        self.counts["samples"] += 1
        self._times(s.stamp)

    def write_odometry(self, o: Odometry) -> None:
        self._w.add_message(
            self._odom_ch[o.source],
            log_time=o.stamp,
            publish_time=o.stamp,
            sequence=o.seq % 2**32,
            data=serialize_odometry(o),
        )
        self.counts[o.source] += 1
        self._times(o.stamp)

    def flush(self) -> None:
        """Hands what is written to the OS; at most every chunk_seconds also finishes the chunk being
        filled, so a SIGKILL loses at most that long of data (recover() reads the rest)."""
        now = time.monotonic()
        if now - self._chunk_at >= self.chunk_seconds and hasattr(self._w, "flush"):
            self._w.flush()  # mcap ≥ 1.2: finishes the open chunk (compression works per chunk)
            self._chunk_at = now
        self._f.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._f.close()
        if self.bag_dir is not None:
            self._write_metadata(self.bag_dir)

    def _write_metadata(self, bag_dir: Path) -> None:
        write_bag_metadata(
            bag_dir, Path(self.path).name, {t: self.counts[s] for s, t in TOPICS.items()}, self._t_min, self._t_max
        )

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_bag_metadata(
    bag_dir: Path, mcap_name: str, counts: dict[str, int], t_min: int | None, t_max: int | None
) -> None:
    """metadata.yaml, rosbag2 version 5 (Humble's; newer ros2 bag and rosbags read it too).
    Only the CDR topics: ros2 bag cannot convert the JSON fused channel, rosbags refuses it."""
    start, duration = (t_min, t_max - t_min) if t_min is not None and t_max is not None else (0, 0)
    odom = {t: counts.get(t, 0) for t in TOPICS.values()}
    n = sum(odom.values())
    info = {
        "version": 5,
        "storage_identifier": "mcap",
        "relative_file_paths": [mcap_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": n,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic,
                    "type": ODOMETRY_TYPE,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": QOS_PROFILE,
                },
                "message_count": c,
            }
            for topic, c in odom.items()
        ],
        "compression_format": "",
        "compression_mode": "",
        "files": [
            {
                "path": mcap_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": n,
            }
        ],
    }
    tmp = bag_dir / "metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    tmp.replace(bag_dir / "metadata.yaml")


def recover(path: str) -> dict[str, Any]:
    """Rewrites a recording that was cut short (SIGKILL, power loss: no summary, no footer, maybe a torn
    last record) so that mcap's indexed reader, rosbags and Foxglove open it: every complete record up
    to the cut is kept, in order. A .mcap file is rewritten in place (the original kept as
    ``<file>.cut``); a rosbag2 folder also gets its metadata.yaml. Returns what was kept."""
    from mcap.records import Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    p = Path(path)
    bag_dir = p if p.is_dir() else None
    if bag_dir is not None:
        files = sorted(bag_dir.glob("*.mcap"))
        if not files:
            raise FileNotFoundError(f"{p}: no .mcap file in this folder")
        p = files[0]
    profile, schemas, channels, messages, metadata = "", [], [], [], []
    error = None
    with open(p, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Header):
                    profile = rec.profile
                elif isinstance(rec, Schema):
                    schemas.append(rec)
                elif isinstance(rec, Channel):
                    channels.append(rec)
                elif isinstance(rec, Message):
                    messages.append(rec)
                elif isinstance(rec, Metadata):
                    metadata.append(rec)
        except Exception as exc:  # the torn tail: mcap raises several types; everything before it is kept
            error = f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
    tmp = p.with_name(p.name + ".recovering")
    counts: dict[str, int] = {}
    with open(tmp, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile=profile, library="odomlearn record --recover")
        schema_ids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in schemas}
        topic = {}
        channel_ids = {}
        for c in channels:
            channel_ids[c.id] = w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), metadata=dict(c.metadata)
            )
            topic[c.id] = c.topic
        t_min = t_max = None
        for m in messages:
            if m.channel_id not in channel_ids:
                continue
            w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            counts[topic[m.channel_id]] = counts.get(topic[m.channel_id], 0) + 1
            t_min = m.log_time if t_min is None else min(t_min, m.log_time)
            t_max = m.log_time if t_max is None else max(t_max, m.log_time)
        for md in metadata:
            w.add_metadata(md.name, dict(md.metadata))
        w.finish()
    os.replace(p, p.with_name(p.name + ".cut"))
    os.replace(tmp, p)
    if bag_dir is not None:
        write_bag_metadata(bag_dir, p.name, counts, t_min, t_max)
    logging.getLogger(__name__).info("recovered %s: %s (%s)", p, counts, error or "no torn record")
    return {"path": str(p), "messages": counts, "torn": error}
