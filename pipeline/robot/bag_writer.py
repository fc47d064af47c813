"""Writing ROS 2 bags without ROS: one MCAP file, or a rosbag2 folder as ``ros2 bag record -s mcap``
writes it.

Every MCAP file has profile ``ros2``, ``ros2msg`` schemas (the stored definition texts) and
``cdr`` messages, each channel with the ``offered_qos_profiles`` (and an empty
``topic_type_hash``) metadata rosbag2's mcap storage gives it. A rosbag2 folder ``NAME`` holds
``NAME_0.mcap``, ``NAME_1.mcap`` ... (split by log time every ``split_s`` seconds, as
``--max-bag-duration`` splits) and ``metadata.yaml`` in rosbag2's format version 8 (Jazzy;
ros2/rosbag2 rosbag2_storage/include/rosbag2_storage/yaml.hpp and bag_metadata.hpp): version,
storage_identifier, duration, starting_time, message_count, topics_with_message_count
(topic_metadata name/type/serialization_format/offered_qos_profiles/type_description_hash and
message_count), compression_format/mode, relative_file_paths, files (path, starting_time,
duration, message_count), custom_data, ros_distro. Times are log (receive) times, in ns.
The QoS string is a YAML list with the policies as integers (version < 9): history 3 (unknown,
which a recorder reads off the graph), depth 0, reliability 1 (reliable), durability 2
(volatile), liveliness 1 (automatic), durations "infinite".

Both are written atomically: a temporary file or folder beside the target, renamed into place;
a failure leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from pipeline.store.atomic import replacing
from pipeline.errors import PipelineError
from pipeline.robot.limits import MIN_SPLIT_S  # rosbag2's --max-bag-duration counts whole seconds

_INFINITE = {"sec": 9223372036, "nsec": 854775807}
RELIABLE_QOS = [{"history": 3, "depth": 0, "reliability": 1, "durability": 2, "deadline": _INFINITE,
                 "lifespan": _INFINITE, "liveliness": 1, "liveliness_lease_duration": _INFINITE,
                 "avoid_ros_namespace_conventions": False}]
ROS_DISTRO = "jazzy"
# A folder's metadata.yaml custom_data key for the simulator's settings (JSON): where a bag of any
# storage keeps them (an MCAP file also has its metadata record ``simulation``).
SIMULATION_KEY = "pipeline.simulation"


@dataclass(frozen=True)
class Topic:
    name: str
    ros_type: str  # pkg/msg/Name
    definition: str  # the stored schema text
    qos: tuple[dict[str, Any], ...] = ()  # offered QoS profiles; default: reliable, volatile
    type_hash: str = ""  # RIHS01_..., as Jazzy and later store it ("" as Humble and Iron's mcap plugin)

    def qos_string(self) -> str:
        import yaml  # type: ignore[import-untyped, unused-ignore]  # PyYAML ships no stubs (types-PyYAML is not installed)

        # Through JSON: fresh objects, so the dump has no YAML anchors for the shared durations.
        profiles = json.loads(json.dumps(list(self.qos) or RELIABLE_QOS))
        return yaml.safe_dump(profiles, sort_keys=False).rstrip("\n")


@dataclass(frozen=True)
class Message:
    topic: str
    data: dict[str, Any]  # the message's fields
    log_time: int  # ns, the recorder's receive time
    publish_time: int  # ns
    sequence: int = 0


def is_folder_target(out: Path) -> bool:
    """A rosbag2 folder is wanted for an existing directory or a name without ``.mcap``."""
    out = Path(out)
    return out.is_dir() or out.suffix != ".mcap"


class _McapFile:
    """One ROS 2 MCAP file: schemas and channels registered as their topics first appear."""

    def __init__(self, path: Path, topics: dict[str, Topic], metadata: dict[str, dict[str, str]]):
        from mcap.writer import Writer
        from mcap.well_known import SchemaEncoding
        from mcap_ros2 import __version__
        from mcap_ros2._dynamic import serialize_dynamic

        self._serialize_dynamic, self._ros2 = serialize_dynamic, SchemaEncoding.ROS2
        self.path = path
        self._file = open(path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library=f"pipeline bag_writer (mcap-ros2-support {__version__})")
        for name, record in metadata.items():
            self._writer.add_metadata(name, record)
        self._topics = topics
        self._channels: dict[str, tuple[int, Callable[[Any], bytes]]] = {}
        self.first = self.last = 0  # log times (ns) of its first and last message, from the first write on
        self.count = 0

    def write(self, m: Message) -> None:
        if m.topic not in self._channels:
            t = self._topics[m.topic]
            schema = self._writer.register_schema(t.ros_type, self._ros2, t.definition.encode())
            channel = self._writer.register_channel(m.topic, "cdr", schema, metadata={
                "offered_qos_profiles": t.qos_string(), "topic_type_hash": t.type_hash})
            encoders = self._serialize_dynamic(t.ros_type, t.definition)
            self._channels[m.topic] = (channel, encoders[t.ros_type])
        channel, encode = self._channels[m.topic]
        self._writer.add_message(channel, log_time=m.log_time, data=encode(m.data), publish_time=m.publish_time,
                                 sequence=m.sequence)
        self.first = m.log_time if not self.count else min(self.first, m.log_time)
        self.last = m.log_time if not self.count else max(self.last, m.log_time)
        self.count += 1

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


def write_mcap(out: Path, topics: Iterable[Topic], messages: Iterable[Message],
               metadata: dict[str, dict[str, str]] | None = None) -> Path:
    """One MCAP file holding every message (in the order given: log-time order)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    by_name = {t.name: t for t in topics}
    with replacing(out, ".mcap.partial") as tmp:
        f = _McapFile(tmp, by_name, metadata or {})
        try:
            for m in messages:
                f.write(m)
        finally:
            f.close()
    return out


def _replaceable(folder: Path, suffixes: tuple[str, ...] = (".mcap", ".db3", ".zstd")) -> bool:
    """An existing target folder may be replaced when empty or a rosbag2 folder of bag files."""
    entries = list(folder.iterdir())
    return not entries or ((folder / "metadata.yaml").is_file()
                           and all(p.name == "metadata.yaml" or p.suffix in suffixes for p in entries))




def write_rosbag2(out: Path, topics: Iterable[Topic], messages: Iterable[Message],
                  metadata: dict[str, dict[str, str]] | None = None, split_s: float = 0.0,
                  custom_data: dict[str, str] | None = None, ros_distro: str = ROS_DISTRO) -> Path:
    """A rosbag2 folder: ``out/metadata.yaml`` and ``out/<name>_<i>.mcap``, a new file whenever
    ``split_s`` (> 0) seconds of log time have passed since the current file's first message.
    The ``metadata`` records go into every file."""
    import yaml

    out = Path(out)
    if out.exists() and not (out.is_dir() and _replaceable(out)):
        raise PipelineError(f"{out}: exists and is not a rosbag2 folder of MCAP files (refusing to replace it)")
    if split_s < 0:
        raise PipelineError(f"option --split-s: {split_s} must be positive (0: one file)")
    if split_s and not split_s >= MIN_SPLIT_S:
        raise PipelineError(f"option --split-s: {split_s:g} s is shorter than {MIN_SPLIT_S:g} s (0: one file); "
                            "rosbag2 splits by whole seconds")
    out.parent.mkdir(parents=True, exist_ok=True)
    topics = list(topics)
    by_name = {t.name: t for t in topics}
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        files: list[_McapFile] = []
        counts = {t.name: 0 for t in topics}
        current: _McapFile | None = None
        for m in messages:
            if current is None or (split_s > 0 and m.log_time - current.first >= split_s * 1e9):
                if current is not None:
                    current.close()
                current = _McapFile(tmp / f"{out.name}_{len(files)}.mcap", by_name, metadata or {})
                files.append(current)
            current.write(m)
            counts[m.topic] += 1
        if current is None:
            raise PipelineError(f"{out}: no messages to write")
        current.close()
        start = min(f.first for f in files)
        end = max(f.last for f in files)
        info = {
            "version": 8,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": int(end - start)},
            "starting_time": {"nanoseconds_since_epoch": int(start)},
            "message_count": int(sum(counts.values())),
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.ros_type, "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos_string(), "type_description_hash": t.type_hash},
                 "message_count": counts[t.name]} for t in topics if counts[t.name]],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path.name for f in files],
            "files": [{"path": f.path.name, "starting_time": {"nanoseconds_since_epoch": int(f.first)},
                       "duration": {"nanoseconds": int(f.last - f.first)}, "message_count": f.count} for f in files],
            "custom_data": dict(custom_data) if custom_data else None,
            "ros_distro": ros_distro,
        }
        (tmp / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        _swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _swap_in(tmp: Path, out: Path) -> None:
    """The finished folder ``tmp`` put at ``out`` with the modes a recorder leaves; an existing
    ``out`` is replaced in two renames, the old folder whole until the new one is in (and back
    in place if that fails)."""
    for p in [tmp, *tmp.iterdir()]:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old.{os.getpid()}")
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None and not out.exists():
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write(out: Path, topics: Iterable[Topic], messages: Iterable[Message],
          metadata: dict[str, dict[str, str]] | None = None, split_s: float = 0.0,
          storage: str = "mcap", compression: str = "none", custom_data: dict[str, str] | None = None,
          ros_distro: str = ROS_DISTRO) -> Path:
    """A .mcap file, or a rosbag2 folder (:func:`is_folder_target`); sqlite3 storage or a
    compressed bag is a rosbag2 folder written by rosbags (:func:`write_rosbags`)."""
    if (storage, compression) != ("mcap", "none"):
        if not is_folder_target(out):
            raise PipelineError(f"option --out {out}: a {storage} bag{'' if compression == 'none' else ', ' + compression + '-compressed,'} "
                                f"is a rosbag2 folder (as ros2 bag record writes it): give a folder name")
        if split_s:
            raise PipelineError(f"option --split-s: split files are written for uncompressed MCAP bags only "
                                f"(not --storage {storage} --compression {compression})")
        return write_rosbags(out, topics, messages, storage, compression, custom_data, ros_distro)
    if is_folder_target(out):
        return write_rosbag2(out, topics, messages, metadata, split_s, custom_data, ros_distro)
    if split_s:
        raise PipelineError(f"{out}: --split-s needs a rosbag2 folder (an --out without .mcap)")
    return write_mcap(out, topics, messages, metadata)


def write_rosbags(out: Path, topics: Iterable[Topic], messages: Iterable[Message], storage: str, compression: str,
                  custom_data: dict[str, str] | None = None, ros_distro: str = ROS_DISTRO) -> Path:
    """A rosbag2 folder in ``storage`` (mcap or sqlite3), zstd-``compression`` none, message or
    file, written by rosbags' Writer (rosbag2 format version 9): the library a lab's own tools
    use without ROS, so that what the simulator writes in these forms is rosbag2's, not ours."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from mcap_ros2._dynamic import serialize_dynamic

    out = Path(out)
    if out.exists() and not (out.is_dir() and _replaceable(out)):
        raise PipelineError(f"{out}: exists and is not a rosbag2 folder (refusing to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    by_name = {t.name: t for t in topics}
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    tmp = staging / out.name  # rosbags names the files after the folder, as rosbag2 does
    try:
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        writer = Writer(tmp, version=9, storage_plugin=plugin)
        if compression != "none":
            writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            writer.set_custom_data(key, value)
        writer.open()
        try:
            connections: dict[str, tuple[Any, Callable[[Any], bytes]]] = {}
            count = 0
            for m in messages:
                if m.topic not in connections:
                    t = by_name[m.topic]
                    conn = writer.add_connection(t.name, t.ros_type, msgdef=t.definition, rihs01=t.type_hash,
                                                 offered_qos_profiles=_qos(t))
                    connections[m.topic] = (conn, serialize_dynamic(t.ros_type, t.definition)[t.ros_type])
                conn, encode = connections[m.topic]
                writer.write(conn, m.log_time, encode(m.data))
                count += 1
            if not count:
                raise PipelineError(f"{out}: no messages to write")
        finally:
            writer.close()
        _set_distro(tmp / "metadata.yaml", ros_distro)
        _swap_in(tmp, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def _qos(t: Topic) -> list[Any]:
    """rosbags' QoS records for a topic's offered profiles."""
    from rosbags.rosbag2.metadata import parse_qos

    return list(parse_qos(t.qos_string()))


def _set_distro(meta_path: Path, ros_distro: str) -> None:
    """rosbags writes ``ros_distro: rosbags``; a bag from a lab's recorder names its distribution."""
    import yaml

    doc = yaml.safe_load(meta_path.read_text())
    doc["rosbag2_bagfile_information"]["ros_distro"] = ros_distro
    meta_path.write_text(yaml.safe_dump(doc, sort_keys=False))
