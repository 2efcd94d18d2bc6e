"""`odomlearn export IN.mcap -o DIR`: trajectories in TUM format for evo, one file per trajectory
(`--info`: what the file holds).

Reads a recording of `odomlearn record` (or any MCAP with nav_msgs/msg/Odometry channels, or a
fused file of `odomlearn import`) and writes, in DIR:

    odom_corrected.tum  odom_wheel.tum  odom_ekf.tum  odom_fused.tum   one per nav_msgs/Odometry topic
    vio.tum                                                          the valid VIO labels of the fused stream

TUM lines are ``timestamp x y z qx qy qz qw`` (timestamp in seconds, the header stamp), which
`evo_ape tum vio.tum odom_corrected.tum` and `evo_traj tum *.tum` read. A file that ends early
(a recorder that crashed) is read up to its last complete chunk.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

from mcap.reader import NonSeekingReader, make_reader

from odomlearn.common.io.fused import FUSED_TOPIC
from odomlearn.common.io.tum import tum_row, write_tum
from odomlearn.common.odometry.rotations import yaw_quaternion
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, deserialize_odometry
from odomlearn.common.runtime import cli
from odomlearn.common.wire.messages import FusedSample

log = logging.getLogger("odomlearn.export")


class ExportError(Exception):
    pass


def iter_messages(path: str | Path) -> Iterator[tuple[str, str, str, int, bytes]]:
    """(topic, schema name, message encoding, log time, data) of every message, in log-time order
    for a finished file; in file order up to the last complete chunk for an unfinished one."""
    with open(path, "rb") as f:
        summary = None
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer: the recorder did not finish the file
            summary = None
        if summary is not None and summary.chunk_indexes:
            f.seek(0)
            for schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
                yield ch.topic, schema.name if schema else "", ch.message_encoding, msg.log_time, msg.data
            return
        f.seek(0)
        n = 0
        try:
            for schema, ch, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += 1
                yield ch.topic, schema.name if schema else "", ch.message_encoding, msg.log_time, msg.data
        except Exception as exc:
            log.warning(
                "%s ends early (%s): read %d messages up to the last complete chunk",
                path,
                " ".join(str(exc).split())[:120] or type(exc).__name__,
                n,
            )


def tum_name(topic: str) -> str:
    if topic == FUSED_TOPIC:
        return "vio.tum"
    name = topic.strip("/").removeprefix("odomlearn/").replace("/", "_") or "root"
    return f"{name}.tum"


def export(path: str | Path, out_dir: str | Path) -> dict[str, int]:
    """Writes the TUM files; returns {file name: poses written}."""
    path, out_dir = Path(path), Path(out_dir)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ExportError(f"{path}: not an MCAP file")
    lines: dict[str, list[tuple[int, str]]] = {}
    for topic, schema, enc, _log_time, data in iter_messages(path):
        if topic == FUSED_TOPIC and enc == "json":
            s = FusedSample.model_validate_json(data)
            if s.label_valid and s.label is not None:
                lines.setdefault(tum_name(topic), []).append(
                    (s.stamp, tum_row(s.stamp, s.label.x, s.label.y, 0.0, *yaw_quaternion(s.label.theta)))
                )
        elif schema == ODOMETRY_TYPE and enc == "cdr":
            m = deserialize_odometry(data)
            t = int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)
            p, q = m.pose.pose.position, m.pose.pose.orientation
            lines.setdefault(tum_name(topic), []).append((t, tum_row(t, p.x, p.y, p.z, q.x, q.y, q.z, q.w)))
    if not lines:
        raise ExportError(f"{path}: no nav_msgs/msg/Odometry channel and no valid label on {FUSED_TOPIC}")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, rows in sorted(lines.items()):
        rows.sort(key=lambda r: r[0])  # evo wants increasing stamps
        written[name] = write_tum(str(out_dir / name), (r[1] for r in rows), f"{name[:-4]} from {path.name}")
    return written


def info(path: str | Path) -> str:
    """What is in a finished MCAP file, as `ros2 bag info` / `mcap info` would list it: one row per
    channel (topic, message encoding, schema, schema encoding, messages) and its chunks."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception as exc:  # mcap raises several types for a file without its footer
            raise ExportError(
                f"{path}: no summary ({' '.join(str(exc).split())[:80] or type(exc).__name__}): a recording that "
                "was cut short? odomlearn record --recover PATH"
            ) from None
    if summary is None or summary.statistics is None:
        raise ExportError(f"{path}: no summary: a recording that was cut short? odomlearn record --recover PATH")
    counts = summary.statistics.channel_message_counts
    rows = [("topic", "enc", "schema", "schema enc", "messages")]
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        rows.append(
            (
                ch.topic,
                ch.message_encoding,
                schema.name if schema else "-",
                schema.encoding if schema else "-",
                str(counts.get(cid, 0)),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    kinds = sorted({c.compression or "uncompressed" for c in summary.chunk_indexes})
    size = path.stat().st_size
    lines.append(f"({len(summary.chunk_indexes)} {'/'.join(kinds)} chunks; {size / 1e6:.1f} MB)")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = cli.tool_parser("odomlearn export", __doc__.splitlines()[0])
    p.add_argument("input", help="MCAP recording (odomlearn record) or fused file (odomlearn import)")
    p.add_argument("-o", "--output", metavar="DIR", help="directory for the .tum files")
    p.add_argument("--info", action="store_true", help="list the file's topics and message counts instead")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = cli.parse_args(parser, argv)
    if args.info:
        try:
            print(info(args.input))
        except (ExportError, OSError) as exc:
            cli.fail(str(exc))
        return 0
    if not args.output:
        parser.error("-o/--output DIR is required (or --info)")
    try:
        written = export(args.input, args.output)
    except (ExportError, OSError) as exc:
        print(f"odomlearn export: error: {exc}", file=sys.stderr)
        return 2
    for name, n in written.items():
        print(f"wrote {Path(args.output) / name}: {n} poses")
    if "vio.tum" in written:
        others = [n for n in written if n != "vio.tum"]
        if others:
            print(
                f"compare with evo: evo_ape tum {Path(args.output) / 'vio.tum'} {Path(args.output) / others[0]} --plot"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
