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

from pathlib import Path
from typing import Literal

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
    each finished chunk to the OS, so a crash loses at most the chunk being filled.
    """

    def __init__(
        self,
        output: str,
        chunk_size: int = 256 * 1024,
        fused: FusedSchema | None = None,
        metadata: dict[str, str] | None = None,
    ) -> None:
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
        self.counts = {"fused": 0, **{src: 0 for src in TOPICS}}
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
        self.counts["fused"] += 1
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
        """metadata.yaml, rosbag2 version 5 (Humble's; newer ros2 bag and rosbags read it too).
        Only the CDR topics: ros2 bag cannot convert the JSON fused channel, rosbags refuses it."""
        name = Path(self.path).name
        if self._t_min is not None and self._t_max is not None:
            start, duration = self._t_min, self._t_max - self._t_min
        else:
            start, duration = 0, 0
        n = sum(self.counts[src] for src in TOPICS)
        info = {
            "version": 5,
            "storage_identifier": "mcap",
            "relative_file_paths": [name],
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
                    "message_count": self.counts[src],
                }
                for src, topic in TOPICS.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": n,
                }
            ],
        }
        tmp = bag_dir / "metadata.yaml.tmp"
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        tmp.replace(bag_dir / "metadata.yaml")

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
