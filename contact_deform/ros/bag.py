"""rosbag2-compatible MCAP bags: a writer (context manager, idempotent ``finish``), readers,
and recovery of a bag whose writer was killed.

Layout as ``ros2 bag record -s mcap`` (Jazzy) writes it: a directory ``<name>/`` holding
``<name>_0.mcap`` and ``metadata.yaml``. The .mcap alone is also a complete bag: profile
``ros2``, schemas ``ros2msg`` (msgdefs.message_definition), messages ``cdr``, channel metadata
``offered_qos_profiles`` (YAML) and ``topic_type_hash`` (RIHS01), and a ``rosbag2`` metadata
record holding the serialised bag information. No rclpy import here.

Usage::

    with BagWriter("out/run") as bag:
        bag.add_topic("/pose", "geometry_msgs/msg/PoseStamped", qos_dict("best_effort"))
        bag.write("/pose", cdr_bytes, log_time_ns)

``python -m contact_deform.ros.bag recover BROKEN.mcap OUT_DIR`` rewrites every complete
message of a truncated file (e.g. after SIGKILL) into a new bag.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from ..errors import BagError
from .msgdefs import message_definition, qos_dict, type_hash

__all__ = ["BagWriter", "BagMessage", "bag_file", "read_messages", "read_topics", "recover",
           "qos_dict"]

METADATA_VERSION = 9
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}


@dataclass
class BagMessage:
    topic: str
    type_name: str      # 'pkg/msg/Type'
    log_time: int       # [ns]
    publish_time: int   # [ns]
    data: bytes         # CDR


def bag_file(path: str | Path) -> Path:
    """The .mcap of a bag directory (from metadata.yaml, else the only .mcap), or the file itself."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise BagError(f"expected a bag directory or an .mcap file, found nothing at {path}")
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            return path / info["relative_file_paths"][0]
        except (KeyError, IndexError, TypeError, yaml.YAMLError) as e:
            raise BagError(f"{meta}: expected rosbag2_bagfile_information with "
                           f"relative_file_paths, found {e!r}") from e
    files = sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise BagError(f"{path}: expected metadata.yaml or exactly one .mcap, found {len(files)}")
    return files[0]


class BagWriter:
    """Writes one rosbag2 MCAP bag directory. Not thread-safe: one writer thread.

    path: the bag directory (created; an existing non-empty one is an error unless
    overwrite). compression: 'none' | 'lz4' | 'zstd' (per chunk). Deterministic: the same
    calls give the same bytes (no wall-clock times are stored).
    """

    def __init__(self, path: str | Path, *, compression: str = "none",
                 chunk_size: int = 1 << 20, overwrite: bool = False) -> None:
        self.dir = Path(path)
        if compression not in _COMPRESSION:
            raise BagError(f"compression: expected one of {sorted(_COMPRESSION)}, found {compression!r}")
        if self.dir.exists() and any(self.dir.iterdir()) and not overwrite:
            raise BagError(f"{self.dir}: bag directory exists and is not empty")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.file = self.dir / f"{self.dir.name}_0.mcap"
        self._fh = open(self.file, "wb")
        self._compression = compression
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._w.start(profile="ros2", library="contact_deform")
        self._topics: dict[str, dict] = {}
        self._schemas: dict[str, int] = {}
        self._t_min: int | None = None
        self._t_max = 0
        self._count = 0
        self.finished = False

    # -- writing
    def add_topic(self, topic: str, type_name: str, qos: dict | list[dict] | None = None) -> int:
        """Register a topic once (again with the same type: no-op). Returns the channel id."""
        if topic in self._topics:
            if self._topics[topic]["type"] != type_name:
                raise BagError(f"topic {topic}: registered as {self._topics[topic]['type']}, "
                               f"now {type_name}")
            return self._topics[topic]["id"]
        if type_name not in self._schemas:
            self._schemas[type_name] = self._w.register_schema(
                name=type_name, encoding="ros2msg",
                data=message_definition(type_name).encode())
        profiles = [qos or qos_dict()] if not isinstance(qos, list) else qos
        qos_yaml = yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False)
        thash = type_hash(type_name)
        cid = self._w.register_channel(topic=topic, message_encoding="cdr",
                                       schema_id=self._schemas[type_name],
                                       metadata={"offered_qos_profiles": qos_yaml,
                                                 "topic_type_hash": thash})
        self._topics[topic] = {"id": cid, "type": type_name, "qos": profiles, "hash": thash,
                               "count": 0}
        return cid

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None) -> None:
        """One CDR message; times in integer nanoseconds."""
        if self.finished:
            raise BagError(f"{self.file}: write after finish()")
        t = self._topics.get(topic)
        if t is None:
            raise BagError(f"topic {topic} not registered; registered: {sorted(self._topics)}")
        log_time = int(log_time)
        self._w.add_message(channel_id=t["id"], log_time=log_time, data=data,
                            publish_time=log_time if publish_time is None else int(publish_time),
                            sequence=t["count"])
        t["count"] += 1
        self._count += 1
        self._t_min = log_time if self._t_min is None else min(self._t_min, log_time)
        self._t_max = max(self._t_max, log_time)

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS (what SIGKILL cannot take back)."""
        if not self.finished:
            self._w.flush()

    # -- closing
    def info(self) -> dict:
        """The rosbag2_bagfile_information mapping (metadata version 9)."""
        start = self._t_min or 0
        dur = max(0, self._t_max - start) if self._count else 0
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": dur},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self._count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": t["type"],
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t["qos"],
                                    "type_description_hash": t["hash"]},
                 "message_count": t["count"]}
                for name, t in self._topics.items()],
            "compression_format": "" if self._compression == "none" else self._compression,
            "compression_mode": "",
            "relative_file_paths": [self.file.name],
            "files": [{"path": self.file.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": dur},
                       "message_count": self._count}],
            "custom_data": None,
            "ros_distro": "jazzy",
        }

    def finish(self) -> None:
        """Write the metadata record, the MCAP summary and metadata.yaml. Idempotent."""
        if self.finished:
            return
        self.finished = True
        info = self.info()
        try:
            self._w.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(
                info, sort_keys=False, default_flow_style=False)})
            self._w.finish()
        finally:
            self._fh.close()
        (self.dir / "metadata.yaml").write_text(yaml.safe_dump(
            {"rosbag2_bagfile_information": info}, sort_keys=False, default_flow_style=False))

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.finish()

    @property
    def message_count(self) -> int:
        return self._count

    def topic_counts(self) -> dict[str, int]:
        return {k: v["count"] for k, v in self._topics.items()}


def _to_bag_message(schema: Schema | None, channel: Channel, message: Message) -> BagMessage:
    return BagMessage(channel.topic, schema.name if schema else "", message.log_time,
                      message.publish_time, bytes(message.data))


def read_messages(path: str | Path, topics: Iterable[str] | None = None,
                  *, stream: bool = False) -> Iterator[BagMessage]:
    """Messages of a bag (directory or .mcap) in log-time order.

    stream=True reads sequentially in file order and stops at the first damaged record with
    a BagError (every message before it has been yielded) -- for truncated or corrupt files.
    """
    f = bag_file(path)
    want = set(topics) if topics is not None else None
    if not stream:
        try:
            with open(f, "rb") as fh:
                for schema, channel, message in make_reader(fh).iter_messages(
                        topics=list(want) if want is not None else None, log_time_order=True):
                    yield _to_bag_message(schema, channel, message)
        except (McapError, OSError, EOFError, ValueError, KeyError) as e:
            raise BagError(f"{f}: not a complete MCAP file ({type(e).__name__}: {e}); "
                           f"read it with stream=True or recover it") from e
        return
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    n = 0
    with open(f, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise BagError(f"{f}: message on unknown channel {rec.channel_id}")
                    if want is None or ch.topic in want:
                        n += 1
                        yield _to_bag_message(schemas.get(ch.schema_id), ch, rec)
        except BagError:
            raise
        except Exception as e:  # noqa: BLE001 - any parse failure is the damage point
            raise BagError(f"{f}: damaged after {n} messages at byte {fh.tell()} "
                           f"({type(e).__name__}: {e})") from e


def read_topics(path: str | Path) -> dict[str, dict]:
    """topic -> {'type', 'qos' (list of dicts), 'hash'} from the channels of a bag."""
    f = bag_file(path)
    out = {}
    with open(f, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except (McapError, OSError, ValueError) as e:
            raise BagError(f"{f}: cannot read the MCAP summary ({e})") from e
        if summary is None:
            raise BagError(f"{f}: no MCAP summary (truncated?): recover it first")
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            out[ch.topic] = {"type": sc.name if sc else "",
                             "qos": yaml.safe_load(ch.metadata.get("offered_qos_profiles", "[]")),
                             "hash": ch.metadata.get("topic_type_hash", "")}
    return out


def recover(src: str | Path, dst: str | Path) -> tuple[int, str | None]:
    """Copy every readable message of a (possibly truncated) bag into a new bag ``dst``.

    Returns (messages recovered, the damage description or None when the file was intact).
    """
    f = bag_file(src)
    qos: dict[str, tuple[str, list]] = {}
    with open(f, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Channel):
                    qos[rec.topic] = yaml.safe_load(rec.metadata.get("offered_qos_profiles", "[]"))
        except Exception:  # noqa: BLE001 - the messages loop below reports the damage
            pass
    damage = None
    with BagWriter(dst) as out:
        try:
            for m in read_messages(f, stream=True):
                out.add_topic(m.topic, m.type_name, qos.get(m.topic) or None)
                out.write(m.topic, m.data, m.log_time, m.publish_time)
        except BagError as e:
            damage = str(e)
        n = out.message_count
    return n, damage


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m contact_deform.ros.bag",
                                 description="Inspect or recover rosbag2 MCAP bags.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("recover", help="rewrite the readable messages of a damaged bag")
    r.add_argument("src")
    r.add_argument("dst")
    i = sub.add_parser("info", help="topics and message counts")
    i.add_argument("bag")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "recover":
            n, damage = recover(a.src, a.dst)
            print(f"recovered {n} messages into {a.dst}" + (f"; {damage}" if damage else ""))
        else:
            counts: dict[str, int] = {}
            for m in read_messages(a.bag):
                counts[m.topic] = counts.get(m.topic, 0) + 1
            for t, meta in read_topics(a.bag).items():
                print(f"{t:40s} {meta['type']:40s} {counts.get(t, 0)}")
    except BagError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
