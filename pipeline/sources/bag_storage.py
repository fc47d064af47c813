"""The storage of a ROS 2 bag, every kind a lab records: which files hold it, in what format, and
their messages in log-time order as (topic, stored definition, raw CDR bytes).

rosbag2 writes two storages and two compression modes, and a lab meets all four combinations:
- **MCAP** (``-s mcap``; the default from Jazzy on), read with the ``mcap`` library, Foxglove's
  reference reader: summary CRC checked, chunks CRC-checked as they are read, a damaged chunk
  named with its offset and topics (:func:`pipeline.sources.ros2_bag.read_error`).
- **sqlite3** (``.db3``; Humble's default), read with ``rosbags``' storage reader, the
  maintained pure-Python implementation of rosbag2's formats: it knows every schema version of
  the database (Humble's stores no message definitions, later ones a ``message_definitions``
  table), which a hand-written reader would have to track release by release.
- **compression** (``--compression-format zstd``): ``message`` mode compresses each payload (it is
  decompressed per message, so one bad payload is one undecodable message, as in an
  uncompressed bag); ``file`` mode compresses each split file whole (``NAME_0.mcap.zstd``), which
  is decompressed into a temporary folder and read as an uncompressed one.

A bag is one file (``.mcap``, ``.db3``, or either with ``.zstd``) or a rosbag2 folder: its
``metadata.yaml`` lists the files in order (``relative_file_paths``); a folder without it is
taken only when its files are exactly rosbag2's split names ``<folder>_0.<ext>``,
``<folder>_1.<ext>`` ... A file's kind is read from its first bytes, never guessed from its
name, so a renamed file gets an error that says what it is.

Where a bag stores no definition for a type (Humble's sqlite3, or an IDL definition), the stack's
own is used (:mod:`pipeline.robot.messages`) and the topic is listed in
:attr:`Bag.shipped_definitions`; LBRState's branch is then told by its payload's size.
"""

from __future__ import annotations

import contextlib
import re
import sqlite3
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Collection, Iterator

from mcap.records import Schema

from pipeline.models import data
from pipeline.errors import PipelineError
from pipeline.inputs import open_regular
from pipeline.store.mcap_io import MAGIC as MCAP_MAGIC
from pipeline.recording.layout import PROFILE as RECORDING_PROFILE
from pipeline.robot import messages

SQLITE_MAGIC = b"SQLite format 3\x00"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_OTHER_MAGIC = {b"PAR1": "a Parquet file", b"PK\x03\x04": "a zip archive", b"\x1f\x8b": "a gzip file",
                b"#YAML": "a YAML file", b"rosbag2_": "a rosbag2 metadata.yaml", b"#ROSBAG": "a ROS 1 bag"}
STORAGES = ("mcap", "sqlite3")
COMPRESSIONS = ("none", "message", "file")
CONVERT = ("convert it to an uncompressed MCAP bag with `ros2 bag convert -i BAG -o out.yaml` "
           "(out.yaml: output_bags: [{uri: BAG_MCAP, storage_id: mcap}])")


@dataclass(frozen=True)
class Layout:
    """Where a bag's data is and how it is stored."""

    path: Path  # what was given: a file or a rosbag2 folder
    files: tuple[Path, ...]  # the stored files in order, as stored (compressed ones too)
    storage: str  # "mcap" | "sqlite3"
    compression: str  # "none" | "message" | "file"
    custom_data: dict[str, str] = field(default_factory=dict)  # metadata.yaml's custom_data
    ros_distro: str = ""

    @property
    def where(self) -> str:
        return str(self.path)

    def describe(self) -> str:
        """e.g. ``sqlite3, zstd message-compressed, 2 files``."""
        packed = "" if self.compression == "none" else f", zstd {self.compression}-compressed"
        return f"{self.storage}{packed}, {len(self.files)} file{'s' if len(self.files) != 1 else ''}"


def sniff(path: Path) -> str:
    """What a file is, from its first bytes: ``mcap``, ``sqlite3``, ``zstd``, or a phrase saying
    what else it is ("a Parquet file", "not a ROS 2 bag file")."""
    with open_regular(path, "no such file") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite3"
    if head.startswith(ZSTD_MAGIC):
        return "zstd"
    for magic, what in _OTHER_MAGIC.items():
        if head.startswith(magic):
            return what
    if not head:
        return "an empty file"
    return "not a ROS 2 bag file"


def _storage_of(path: Path) -> str:
    """The storage of a file-compressed file, from the name rosbag2 gives it (NAME.mcap.zstd)."""
    inner = Path(path.name.removesuffix(".zstd")).suffix
    return {".mcap": "mcap", ".db3": "sqlite3"}.get(inner, "")


def layout(bag: Path) -> Layout:
    """The bag's layout, checked: a one-line error naming the file or folder otherwise."""
    bag = Path(bag)
    if bag.is_file():
        return _single_file(bag)
    if not bag.is_dir():
        raise PipelineError(f"{bag}: not a regular file or a rosbag2 folder" if bag.exists() else f"{bag}: no such bag")
    meta_path = bag / "metadata.yaml"
    if meta_path.is_file():
        found = _from_metadata(bag, meta_path)
    else:
        found = _split_files(bag)
    for p in found.files:
        kind = sniff(p)
        expected = "zstd" if found.compression == "file" else found.storage
        if kind != expected:
            what = {"mcap": "an MCAP file", "sqlite3": "a sqlite3 database", "zstd": "a zstd-compressed file"}
            raise PipelineError(f"{p}: listed in the bag {bag.name} as {what[expected]}, but it is "
                                f"{what.get(kind, kind)}")
    return found


def _single_file(path: Path) -> Layout:
    kind = sniff(path)
    if kind == "mcap" and mcap_profile(path) == RECORDING_PROFILE:
        raise PipelineError(f"{path}: a recording of this pipeline (already ingested), not a ROS 2 bag: "
                            f"`pipeline run {path}` processes it")
    if kind in STORAGES:
        return Layout(path, (path,), kind, "none")
    if kind == "zstd":
        storage = _storage_of(path)
        if not storage:
            raise PipelineError(f"{path}: a zstd-compressed file whose name does not say its storage "
                                f"(rosbag2 names them NAME.mcap.zstd or NAME.db3.zstd)")
        return Layout(path, (path,), storage, "file")
    raise PipelineError(f"{path}: {kind}, not a ROS 2 bag (a .mcap or .db3 file, or a rosbag2 folder)")


def _split_files(bag: Path) -> Layout:
    """A folder without metadata.yaml: rosbag2's own split names, numbered from 0 without a gap."""
    found = sorted(p for p in bag.iterdir() if p.is_file() and re.search(r"\.(mcap|db3)(\.zstd)?$", p.name))
    numbered: dict[int, Path] = {}
    for p in found:
        m = re.fullmatch(re.escape(bag.name) + r"_(\d+)\.(mcap|db3)(\.zstd)?", p.name)
        if m:
            numbered[int(m.group(1))] = p
    kinds = {Path(p.name.removesuffix(".zstd")).suffix for p in found}
    if (not found or len(numbered) != len(found) or sorted(numbered) != list(range(len(numbered))) or len(kinds) > 1
            or len({p.name.endswith(".zstd") for p in found}) > 1):
        names = ", ".join(p.name for p in found[:6]) + (" ..." if len(found) > 6 else "") or "none"
        raise PipelineError(f"{bag}: a bag folder without metadata.yaml whose files ({names}) are not rosbag2's split "
                            f"files {bag.name}_0.mcap, {bag.name}_1.mcap ... (or .db3); pass the files one at a time, "
                            f"or restore metadata.yaml (ros2 bag reindex)")
    files = tuple(numbered[k] for k in sorted(numbered))
    compressed = files[0].name.endswith(".zstd")
    return Layout(bag, files, _storage_of(files[0]) or "mcap", "file" if compressed else "none")


def _from_metadata(bag: Path, meta_path: Path) -> Layout:
    import yaml  # type: ignore[import-untyped, unused-ignore]  # PyYAML ships no stubs (types-PyYAML is not installed)

    try:
        with open_regular(meta_path, "no such file") as f:
            doc = yaml.safe_load(f.read().decode())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{meta_path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    except OSError as exc:
        raise PipelineError(f"{meta_path}: cannot read ({exc.strerror})") from None
    except RecursionError:
        # PyYAML composes nested collections recursively: a few thousand levels exhaust Python's
        # stack. rosbag2's metadata nests four deep.
        raise PipelineError(f"{meta_path}: not a rosbag2 metadata file (YAML nested too deeply)") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise PipelineError(f"{meta_path}: no rosbag2_bagfile_information (not a rosbag2 metadata file)")
    storage = info.get("storage_identifier", "mcap")
    if storage not in STORAGES:
        raise PipelineError(f"{meta_path}: storage_identifier is {storage!r}; MCAP and sqlite3 bags are read: "
                            f"{CONVERT}")
    mode = str(info.get("compression_mode") or "none").lower()
    fmt = str(info.get("compression_format") or "")
    if mode not in COMPRESSIONS:
        raise PipelineError(f"{meta_path}: compression_mode is {info.get('compression_mode')!r}, expected message, "
                            f"file or none")
    if mode != "none" and fmt != "zstd":
        raise PipelineError(f"{meta_path}: a {mode}-compressed bag in {fmt or 'no named'} format; zstd is read: "
                            f"{CONVERT}")
    paths = info.get("relative_file_paths")
    if not isinstance(paths, list) or not paths:
        raise PipelineError(f"{meta_path}: relative_file_paths lists no files")
    for p in paths:  # a path read from a file: followed only inside the bag's folder
        if not isinstance(p, str) or not data.inside(p):
            raise PipelineError(f"{meta_path}: relative_file_paths lists {p!r}, which is not a path inside the bag "
                                f"folder {bag} (relative, without '..')")
    files = tuple(bag / p for p in paths)
    missing = [p.name for p in files if not p.is_file()]
    if missing:
        raise PipelineError(f"{meta_path}: lists {missing[0]}, which is not in {bag}"
                            f"{f' ({len(missing)} files missing)' if len(missing) > 1 else ''}")
    custom = info.get("custom_data")
    custom = {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    return Layout(bag, files, storage, mode, custom, str(info.get("ros_distro") or ""))


# --- reading ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StoredMessage:
    file: Path  # the stored file it came from (as the user knows it: the compressed one)
    topic: str
    schema: Schema  # the definition it is decoded with (``data``: the .msg text as rosbag2 joins it)
    encoding: str  # "cdr"
    log_time: int  # ns, the recorder's receive time
    data: bytes  # the CDR payload (decompressed, in a message-compressed bag)
    damage: str = ""  # why the payload could not be had (a compressed payload that does not decompress)


class Bag:
    """An open bag (a context manager): its topics and definitions, and its messages in order.

    ``topics``: topic -> type; ``definitions``: topic -> the stored definition text ("" where the
    bag stores none); ``shipped_definitions``: the topics decoded with the stack's own texts.
    """

    def __init__(self, where: Layout | Path):
        self.layout = where if isinstance(where, Layout) else layout(Path(where))
        self._stack = contextlib.ExitStack()
        self._plain: list[tuple[Path, Path]] | None = None  # (stored file, readable uncompressed file)
        self.topics: dict[str, str] = {}
        self.definitions: dict[str, str] = {}
        self.shipped_definitions: set[str] = set()
        self.metadata_records: dict[str, dict[str, str]] = {}  # MCAP metadata records (the first of each name)
        try:
            self._scan()
        except BaseException:
            self._stack.close()
            raise

    def __enter__(self) -> "Bag":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stack.close()

    @property
    def files(self) -> tuple[Path, ...]:
        return self.layout.files

    def plain_files(self) -> list[tuple[Path, Path]]:
        """(stored file, its uncompressed form): the file itself unless file-compressed, then a
        temporary copy, decompressed once and removed with the bag."""
        if self._plain is None:
            if self.layout.compression != "file":
                self._plain = [(p, p) for p in self.files]
            else:
                import zstandard

                tmp = Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="bag-")))
                plain = []
                for i, p in enumerate(self.files):
                    out = tmp / f"{i}_{p.name.removesuffix('.zstd')}"
                    try:
                        with open_regular(p) as src, open(out, "wb") as dst:
                            zstandard.ZstdDecompressor().copy_stream(src, dst)
                    except zstandard.ZstdError as exc:
                        raise PipelineError(f"{p}: cannot read the bag (a damaged zstd file: {exc})") from None
                    plain.append((p, out))
                self._plain = plain
        return self._plain

    def _scan(self) -> None:
        for stored, path in self.plain_files():
            for topic, ros_type, text in _topics_of(self.layout.storage, stored, path, self.metadata_records):
                if self.topics.setdefault(topic, ros_type) != ros_type:
                    raise PipelineError(f"{self.layout.where}: topic {topic} has schema {self.topics[topic]} in one file "
                                        f"and {ros_type} in {stored.name}")
                if text and not self.definitions.get(topic):
                    self.definitions[topic] = text
                self.definitions.setdefault(topic, "")
        self.shipped_definitions = {t for t, text in self.definitions.items() if not text}

    def messages(self, topics: Collection[str]) -> Iterator[StoredMessage]:
        """The messages of ``topics``, file after file (split files follow one another in time),
        each file's in log-time order."""
        unpack = _decompressor() if self.layout.compression == "message" else None
        for stored, path in self.plain_files():
            read = _mcap_messages if self.layout.storage == "mcap" else _sqlite_messages
            for file, topic, schema, encoding, log_time, raw in read(stored, path, topics):
                damage = ""
                if unpack is not None:
                    try:
                        raw = unpack(raw)
                    except Exception as exc:  # zstandard's errors: the payload, not the file
                        raw, damage = b"", f"a compressed payload that does not decompress ({exc})"
                if not schema.data:
                    schema = shipped_schema(schema.name, raw)
                yield StoredMessage(file, topic, schema, encoding, log_time, raw, damage)


def _decompressor() -> Any:
    import zstandard

    d = zstandard.ZstdDecompressor()

    def unpack(raw: bytes) -> bytes:
        # rosbag2 writes each payload as one zstd frame with its size in the header, which the
        # one-shot call needs; a frame written without it (another writer) is streamed.
        try:
            return d.decompress(raw)
        except zstandard.ZstdError:
            out = d.decompressobj().decompress(raw)
            if not out:
                raise
            return out

    return unpack


def _topics_of(storage: str, stored: Path, path: Path,
               records: dict[str, dict[str, str]]) -> Iterator[tuple[str, str, str]]:
    """(topic, type, stored definition text or "") of one file; its MCAP metadata records into
    ``records``."""
    if storage == "mcap":
        from mcap.reader import make_reader

        from pipeline.sources.ros2_bag import PARSE_ERRORS, open_file, read_error

        try:
            with open_file(path, stored) as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None:
                    raise PipelineError(f"{stored}: not a complete MCAP file (no summary: truncated?)")
                for m in reader.iter_metadata():
                    records.setdefault(m.name, dict(m.metadata))
        except PARSE_ERRORS as exc:
            raise read_error(path, exc, stored) from None
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            if schema is None:
                yield ch.topic, "", ""
                continue
            try:
                text = schema.data.decode() if schema.encoding == "ros2msg" else ""
            except UnicodeDecodeError:
                raise PipelineError(f"{stored}: topic {ch.topic}: its stored {schema.name} definition is not text") from None
            yield ch.topic, schema.name, text
    else:
        with _sqlite_reader(stored, path) as reader:
            for conn in reader.connections:
                yield conn.topic, conn.msgtype, _msg_text(conn)


def _msg_text(conn: Any) -> str:
    from rosbags.interfaces import MessageDefinitionFormat

    return conn.msgdef.data if conn.msgdef.format == MessageDefinitionFormat.MSG else ""


@contextlib.contextmanager
def _sqlite_reader(stored: Path, path: Path) -> Iterator[Any]:
    """rosbags' reader of one .db3 file; its errors (and sqlite's) one line naming the file."""
    from rosbags.rosbag2 import Reader, ReaderError

    with contextlib.ExitStack() as stack:
        if path.suffix != ".db3":  # rosbags picks its storage by suffix: a renamed file gets a link
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bag-")))
            (tmp / "bag.db3").symlink_to(path.resolve())
            path = tmp / "bag.db3"
        try:
            reader = Reader(path)
            reader.open()
        except (ReaderError, sqlite3.Error, KeyError, ValueError) as exc:
            raise PipelineError(f"{stored}: cannot read the bag (sqlite3 storage: {_line(exc)})") from None
        stack.callback(reader.close)
        try:
            yield reader
        except (ReaderError, sqlite3.Error) as exc:
            raise PipelineError(f"{stored}: cannot read the bag (sqlite3 storage: {_line(exc)})") from None


def _line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


# Schemas made for the stack's own definitions, for topics whose bag stores none: one id per
# type (LBRState one per branch, told apart by payload size).
_SHIPPED: dict[tuple[str, str], Schema] = {}


def shipped_schema(ros_type: str, payload: bytes | None = None) -> Schema:
    """The stack's definition of ``ros_type`` as a schema; for LBRState the branch whose
    payload size ``payload`` has (fri-1 when neither fits: decoding then says why)."""
    branch = ""
    if ros_type == messages.LBR_STATE:
        branch = messages.lbr_state_variant(len(payload) if payload is not None else 0) or "fri-1"
    key = (ros_type, branch)
    if key not in _SHIPPED:
        known = ros_type in (messages.JOINT_STATE, messages.WRENCH_STAMPED, messages.LBR_STATE)
        text = messages.definition(ros_type, branch or "fri-1") if known else ""  # unknown: undecodable, counted
        _SHIPPED[key] = Schema(id=60000 + len(_SHIPPED), name=ros_type, encoding="ros2msg", data=text.encode())
    return _SHIPPED[key]


_Raw = tuple[Path, str, Schema, str, int, bytes]  # file, topic, schema, encoding, log time, payload


def _sqlite_messages(stored: Path, path: Path, topics: Collection[str]) -> Iterator[_Raw]:
    with _sqlite_reader(stored, path) as reader:
        wanted = [c for c in reader.connections if c.topic in topics]
        schemas = {c.id: Schema(id=c.id, name=c.msgtype, encoding="ros2msg", data=_msg_text(c).encode())
                   for c in wanted}
        for conn, timestamp, raw in reader.messages(wanted):
            yield stored, conn.topic, schemas[conn.id], "cdr", int(timestamp), bytes(raw)


def _mcap_messages(stored: Path, path: Path, topics: Collection[str]) -> Iterator[_Raw]:
    from mcap.reader import make_reader

    from pipeline.sources.ros2_bag import PARSE_ERRORS, open_file, read_error

    none = Schema(id=0, name="", encoding="", data=b"")
    try:
        with open_file(path, stored) as f:
            for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(
                    topics=list(topics), log_time_order=True):
                if schema is None or schema.encoding != "ros2msg":
                    schema = Schema(id=0, name=schema.name, encoding="", data=b"") if schema else none
                yield stored, channel.topic, schema, channel.message_encoding, message.log_time, message.data
    except PipelineError:
        raise
    except PARSE_ERRORS as exc:  # a damaged chunk, a cut record (the library's readers raise all sorts)
        raise read_error(path, exc, stored) from None


def mcap_profile(path: Path) -> str | None:
    """The profile of an MCAP file's header (``ros2`` for a ROS 2 bag), None if it has none."""
    with open_regular(path, "no such file") as f:
        head = f.read(4096)
    # magic, then the Header record: opcode 0x01, u64 length, profile as u32 length + bytes.
    if not head.startswith(MCAP_MAGIC) or head[8:9] != b"\x01" or len(head) < 21:
        return None
    size = int.from_bytes(head[17:21], "little")
    profile = head[21:21 + size]
    return profile.decode(errors="replace") if len(profile) == size else None


def is_bag(path: Path) -> bool:
    """Whether ``path`` is a ROS 2 bag, not a recording: a folder with metadata.yaml or rosbag2's
    split files, a sqlite3 or zstd file, or an MCAP file of profile ``ros2``."""
    path = Path(path)
    try:
        if path.is_dir():
            return (path / "metadata.yaml").is_file() or any(
                re.fullmatch(re.escape(path.name) + r"_0\.(mcap|db3)(\.zstd)?", p.name) for p in path.iterdir())
        if not path.is_file():
            return False
        kind = sniff(path)
        return kind in ("sqlite3", "zstd") or (kind == "mcap" and mcap_profile(path) == "ros2")
    except (OSError, PipelineError):
        return False


def ingest_first(path: Path) -> PipelineError:
    """The error for a bag given where a recording belongs."""
    return PipelineError(f"{path}: this is a ROS 2 bag, not a recording: run `pipeline ingest ros2 {path}` first")
