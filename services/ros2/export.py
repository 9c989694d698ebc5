"""``softsmith export --ros2 run.mcap OUT``: a softsmith recording as a ROS 2 bag - the topics the ROS 2 bridge
publishes (:data:`services.ros2.messages.BRIDGED`), ``ros2msg`` schemas and CDR messages, for ``ros2 bag info``,
``ros2 bag play`` and Foxglove's ROS views.

    softsmith export --ros2 runs/<id>/run.mcap runs/<id>/ros2_bag        # a rosbag2 folder (metadata.yaml + MCAP)
    softsmith export --ros2 runs/<id>/run.mcap runs/<id>/run.ros2.mcap   # the same MCAP file alone

The bag is written by rosbags' rosbag2 writer (format version 9, the MCAP storage plugin: profile ``ros2``, one
``ros2msg`` schema per type - the full definition text - and one ``cdr`` channel per topic, rosbag2's metadata
record inside). Each message keeps the recording's log time (the softsmith message's own time) as its bag time and
its ``stamp_ns`` as its header stamp, as the bridge sends it. Every robot of the recording gets its topics under
``/softsmith/<robot>/``. An output path ending in ``.mcap`` is the storage file alone (``ros2 bag info FILE.mcap``
reads it with its embedded metadata); any other is the rosbag2 folder. The output must not exist.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Any

from common import dataflow
from common import messages as msg
from common.errors import ConfigError, RecordingError
from common.topics import NAMESPACE
from services.recorder.mcap_io import read_mcap
from services.ros2 import messages as rosmsg

log = logging.getLogger("softsmith.export")

_STREAM_OF_KEY = {s.key: s for s in dataflow.STREAMS}


def _stream_of(key: str) -> tuple[str, dataflow.Stream] | None:
    """(robot, stream) of a recorded key ``softsmith/<robot>/<stream key>``, None for any other key."""
    chunks = key.split("/", 2)
    if len(chunks) != 3 or chunks[0] != NAMESPACE:
        return None
    stream = _STREAM_OF_KEY.get(chunks[2])
    return None if stream is None else (chunks[1], stream)


def export_ros2(recording: str | Path, out: str | Path) -> dict[str, int]:
    """Write the ROS 2 bag of ``recording`` at ``out`` (module docstring); returns the messages per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out} exists: the export writes a new bag only")
    single = out.suffix == ".mcap"
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    bag = staging / out.stem if single else out
    counts: dict[str, int] = {}
    decode = msg.DecodeCounter()
    try:
        writer = Writer(bag, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        connections: dict[str, Any] = {}
        with writer:
            for key, log_time_ns, payload in read_mcap(recording):
                found = _stream_of(key)
                if found is None:
                    continue
                robot, stream = found
                m = decode.decode(payload, stream.message)
                if m is None:
                    continue
                base, tip = rosmsg.frames(robot)
                for b in rosmsg.BRIDGED:
                    if b.stream != stream.name:
                        continue
                    topic = f"/{NAMESPACE}/{robot}/{b.topic}"
                    if topic not in connections:
                        connections[topic] = writer.add_connection(topic, b.ros_type, typestore=rosmsg.typestore())
                    writer.write(connections[topic], log_time_ns, rosmsg.serialize(b.make(m, base, tip), b.ros_type))
                    counts[topic] = counts.get(topic, 0) + 1
        if single:
            shutil.move(str(bag / f"{bag.name}.mcap"), out)
    except WriterError as exc:
        raise ConfigError(f"cannot write the ROS 2 bag {out}: {exc}") from exc
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if not counts:
        raise RecordingError(f"{recording}: no bridged stream in it (pose, servo command/applied, controller state, "
                             "correction): nothing exported")
    if decode.rejected:
        log.warning("export: %d recorded message(s) not decodable, left out (%s)", decode.rejected, decode.last_error)
    return counts


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ros2", action="store_true", required=True,
                        help="export as a ROS 2 bag (the one format there is)")
    parser.add_argument("recording", metavar="RUN.mcap", help="a softsmith recording (runs/<id>/run.mcap)")
    parser.add_argument("out", metavar="OUT", help="the bag: a folder, or FILE.mcap for the storage file alone")


def export(args: argparse.Namespace) -> int:
    counts = export_ros2(args.recording, args.out)
    for topic, n in sorted(counts.items()):
        print(f"{topic}: {n}")
    print(f"wrote {args.out} ({sum(counts.values())} messages)")
    return 0
