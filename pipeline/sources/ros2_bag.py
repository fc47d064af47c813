"""A ROS 2 bag as ``ros2 bag record -s mcap`` writes it, read without ROS: its files, its topics
and their schemas, the stored message definitions, and decoding one message with them.

A bag is one .mcap file or a rosbag2 folder (:func:`bag_files`); a folder's files are read as one
stream. Each message is decoded with the definition the bag stores (:class:`Decoders`: one
decoder per schema of each file), and LBRState's stored definition is matched by its field names
to a branch of lbr_fri_idl (:func:`lbr_state_branch`). What the ingest makes of the messages is
:mod:`pipeline.sources.ros2`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import re
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError

from .. import data
from ..errors import PipelineError
from ..mcap_io import MAGIC as MCAP_MAGIC
from ..inputs import open_regular
from ..mcap_scan import PARSE_ERRORS, check_summary_crc, find_damage
from ..robot import messages
from ..robot.session import Session

EXPECTED = {"joint_states": messages.JOINT_STATE, "wrench": messages.WRENCH_STAMPED, "state": messages.LBR_STATE}


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message ("" when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def open_file(path: Path) -> BinaryIO:
    """One of a bag's files, opened (a regular file only: a FIFO would never end the read), its
    summary checked against the footer's CRC: the mcap library's readers find messages through
    the summary's indexes and take its schemas and counts as they are, so a damaged one is
    refused here rather than trusted (the raw data of a session is never guessed at)."""
    f = open_regular(path, "no such file")
    try:
        check_summary_crc(f)
        f.seek(0)
    except McapError as exc:
        f.close()
        raise PipelineError(f"{path}: cannot read the bag ({exc})") from None
    except BaseException:
        f.close()
        raise
    return f


def read_error(path: Path, exc: BaseException) -> PipelineError:
    """The one-line error for a bag file the mcap library's readers failed on: they report a
    damaged chunk as a zstandard or struct error, so the file is read again, chunk by chunk, to
    name the damage and where it is (a chunk: its offset and the topics of its messages)."""
    try:
        with open_file(path) as f:
            where = find_damage(f)
    except (PipelineError, OSError):
        where = None
    return PipelineError(f"{path}: cannot read the bag ({where or f'{type(exc).__name__}: {first_line(exc)}'})")


# --- the bag's files -------------------------------------------------------------------------


def bag_files(bag: Path) -> list[Path]:
    """The MCAP files of a bag, in order: the file itself, or a rosbag2 folder's split files.

    A folder's ``metadata.yaml`` (``rosbag2_bagfile_information``) lists them in
    ``relative_file_paths``. A folder without it is taken only when its .mcap files are exactly
    rosbag2's own split names, ``<folder>_0.mcap``, ``<folder>_1.mcap`` ... with no number
    missing; anything else is an error naming the folder, since a folder of unrelated bags read
    as one stream would be wrong without saying so.
    """
    if bag.is_file():
        return [bag]
    if not bag.is_dir():
        raise PipelineError(f"{bag}: not a regular file or a rosbag2 folder" if bag.exists() else f"{bag}: no such bag")
    meta_path = bag / "metadata.yaml"
    if meta_path.is_file():
        files = _files_from_metadata(bag, meta_path)
    else:
        found = sorted(p for p in bag.glob("*.mcap") if p.is_file())
        numbered = {}
        for p in found:
            m = re.fullmatch(re.escape(bag.name) + r"_(\d+)\.mcap", p.name)
            if m:
                numbered[int(m.group(1))] = p
        if not found or len(numbered) != len(found) or sorted(numbered) != list(range(len(numbered))):
            names = ", ".join(p.name for p in found[:6]) + (" ..." if len(found) > 6 else "") or "none"
            raise PipelineError(f"{bag}: a bag folder without metadata.yaml whose .mcap files ({names}) are not "
                                f"rosbag2's split files {bag.name}_0.mcap, {bag.name}_1.mcap ...; pass the files one "
                                f"at a time, or restore metadata.yaml (ros2 bag reindex)")
        files = [numbered[k] for k in sorted(numbered)]
    for p in files:
        with open_file(p) as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise PipelineError(f"{p}: listed in the bag {bag.name} but not an MCAP file")
    return files


def _files_from_metadata(bag: Path, meta_path: Path) -> list[Path]:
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
    if storage != "mcap":
        raise PipelineError(f"{meta_path}: storage_identifier is {storage!r}; only MCAP bags are read "
                            f"(record with `ros2 bag record -s mcap`)")
    if info.get("compression_mode") or info.get("compression_format"):
        raise PipelineError(f"{meta_path}: a compressed bag ({info.get('compression_format')}, "
                            f"{info.get('compression_mode')}); decompress it first (ros2 bag convert)")
    paths = info.get("relative_file_paths")
    if not isinstance(paths, list) or not paths:
        raise PipelineError(f"{meta_path}: relative_file_paths lists no files")
    for p in paths:  # a path read from a file: followed only inside the bag's folder
        if not isinstance(p, str) or not data.inside(p):
            raise PipelineError(f"{meta_path}: relative_file_paths lists {p!r}, which is not a path inside the bag "
                                f"folder {bag} (relative, without '..')")
    files = [bag / p for p in paths]
    missing = [p.name for p in files if not p.is_file()]
    if missing:
        raise PipelineError(f"{meta_path}: lists {missing[0]}, which is not in {bag}"
                            f"{f' ({len(missing)} files missing)' if len(missing) > 1 else ''}")
    return files


def scan(files: list[Path], where: str) -> dict[str, str]:
    """topic -> schema name over every file (each split file has its own schema records)."""
    from mcap.reader import make_reader

    topics: dict[str, str] = {}
    for path in files:
        try:
            with open_file(path) as f:
                summary = make_reader(f).get_summary()
        except PARSE_ERRORS as exc:
            raise read_error(path, exc) from None
        if summary is None:
            raise PipelineError(f"{path}: not a complete MCAP file (no summary: truncated?)")
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            if topics.setdefault(ch.topic, name) != name:
                raise PipelineError(f"{where}: topic {ch.topic} has schema {topics[ch.topic]} in one file and {name} in "
                                    f"{path.name}")
    return topics


def digest(files: list[Path]) -> str:
    """sha256 of the bag's files, read in order as one stream (a single file: its own sha256)."""
    h = hashlib.sha256()
    for p in files:
        with open(p, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def simulation(files: list[Path]) -> dict[str, Any] | None:
    """The simulator's settings (its MCAP metadata record ``simulation``), when the bag has one,
    checked where the ingest uses them (robot, exercise, stiffness)."""
    from mcap.reader import make_reader

    for p in files:
        try:
            with open_file(p) as f:
                records = [m for m in make_reader(f).iter_metadata() if m.name == "simulation"]
        except PARSE_ERRORS as exc:
            raise read_error(p, exc) from None
        for m in records:
            settings = {}
            for key, text in m.metadata.items():
                try:
                    settings[key] = json.loads(text)
                except ValueError:
                    raise PipelineError(f"{p}: metadata simulation.{key} is not valid JSON") from None
            _check_simulation(p, settings)
            return settings
    return None


def _check_simulation(path: Path, settings: dict[str, Any]) -> None:
    for key in ("robot", "exercise"):
        if not isinstance(settings.get(key, ""), str):
            raise PipelineError(f"{path}: metadata simulation.{key} is not text")
    stiffness = settings.get("stiffness", 0.0)
    if stiffness is not None and (isinstance(stiffness, bool) or not isinstance(stiffness, (int, float))
                                  or not math.isfinite(stiffness) or stiffness < 0):
        raise PipelineError(f"{path}: metadata simulation.stiffness {stiffness!r} is not a non-negative number")


# --- definitions ------------------------------------------------------------------------------


def definition_fields(text: str) -> list[str]:
    """The field names of a stored definition's own type (before the first dependency)."""
    own = text.split("\n" + messages.SEPARATOR)[0]
    names = []
    for line in own.splitlines():
        line = line.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) >= 2 and "=" not in parts[1] and not (len(parts) > 2 and parts[2].startswith("=")):
            names.append(parts[1])
    return names


_BRANCH_FIELDS = {name: definition_fields(text) for name, text in messages.LBR_STATE_DEFINITIONS.items()}


def lbr_state_branch(text: str) -> str:
    """``fri-1`` or ``fri-2`` when the stored LBRState definition has exactly that branch's
    fields (names and order, comments aside), else ``other``."""
    fields = definition_fields(text)
    for name, expected in _BRANCH_FIELDS.items():
        if fields == expected:
            return name
    return "other"


class Decoders:
    """One decoder per schema of one file, the definition being the one the file stores; for
    LBRState also the branch, and the payload size that branch has."""

    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self.factory = DecoderFactory()
        self.branches: dict[int, str] = {}
        self.failed: dict[int, Exception] = {}  # schema id -> why its definition does not parse

    def decode(self, schema: Any, channel: Any, message: Any) -> Any:
        """The message decoded (mcap_ros2's dynamic message object); a ValueError when it cannot
        be (no decoder, a definition that does not parse, or an LBRState payload not of its
        branch's size)."""
        if schema.id in self.failed:
            raise self.failed[schema.id].with_traceback(None)
        try:
            # The vendored rosidl parser prints each bad line to stderr before it raises: the
            # reason goes into the one-line error instead, and once per schema, not per message.
            with contextlib.redirect_stderr(io.StringIO()):
                decoder = self.factory.decoder_for(channel.message_encoding, schema)
        except Exception as exc:  # the parser raises its own exception types
            self.failed[schema.id] = exc
            raise
        if decoder is None:
            raise ValueError(f"no ROS 2 decoder for encoding {channel.message_encoding!r}, schema encoding "
                             f"{getattr(schema, 'encoding', None)!r}")
        if schema.name == messages.LBR_STATE:
            branch = self.branches.setdefault(schema.id, lbr_state_branch(schema.data.decode()))
            size = messages.LBR_STATE_SIZES.get(branch)
            if size is not None and len(message.data) not in (size, size + 4):
                raise ValueError(f"payload of {len(message.data)} bytes, the stored {branch} definition takes {size}")
        return decoder(message.data)

    def branch(self, schema: Any) -> str:
        """The lbr_fri_idl branch of an LBRState schema :meth:`decode` has seen."""
        return self.branches[schema.id]


# --- robot_name -------------------------------------------------------------------------------


def _with_robot_name(session: Session, name: str) -> Session:
    return dataclasses.replace(session, robot_name=name, joint_states_topic="", wrench_topic="", state_topic="")


def recognise_robot_name(session: Session, topics: dict[str, str], where: str) -> Session:
    """The session with the robot_name the bag's topics show, when its own topics are absent
    (``topics``: topic -> schema name). Topics set explicitly in the config are kept."""
    if session.joint_states_topic in topics or session.state_topic in topics:
        return session
    defaults = _with_robot_name(session, session.robot_name)
    if (session.joint_states_topic, session.wrench_topic, session.state_topic) != (
            defaults.joint_states_topic, defaults.wrench_topic, defaults.state_topic):
        return session  # the config names its topics: their absence is reported as such
    candidates = sorted({m.group(1) for topic, schema in topics.items()
                         if (m := re.fullmatch(r"/(\w+)/(joint_states|state)", topic))
                         and schema in (messages.JOINT_STATE, messages.LBR_STATE)})
    if len(candidates) > 1:
        raise PipelineError(f"{where}: topics of several robots ({', '.join(f'/{c}/' for c in candidates)}); "
                            f"set robot_name in the session config")
    return _with_robot_name(session, candidates[0]) if candidates else session
