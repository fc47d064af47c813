"""A ROS 2 bag read without ROS: the stored message definitions, and decoding one message with
them; the MCAP files' opening and damage reporting.

Which files a bag has, in what storage and compression, and their messages in order:
:mod:`pipeline.sources.bag_storage` (:func:`bag_files` lists them). Each message is decoded with the definition the bag stores (:class:`Decoders`: one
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

from pipeline.errors import PipelineError
from pipeline.inputs import open_regular
from pipeline.store.mcap_scan import PARSE_ERRORS, check_summary_crc, find_damage
from pipeline.robot import messages
from pipeline.robot.bag_writer import SIMULATION_KEY
from pipeline.robot.session import Session
from pipeline.sources import bag_storage
from pipeline.sources.bag_storage import MCAP_MAGIC

EXPECTED = {"joint_states": messages.JOINT_STATE, "wrench": messages.WRENCH_STAMPED, "state": messages.LBR_STATE}


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message ("" when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def open_file(path: Path, name: Path | None = None) -> BinaryIO:
    """One of a bag's MCAP files, opened (a regular file only: a FIFO would never end the read),
    its summary checked against the footer's CRC: the mcap library's readers find messages
    through the summary's indexes and take its schemas and counts as they are, so a damaged one
    is refused here rather than trusted (the raw data of a session is never guessed at).
    ``name``: the file as the user knows it, for errors (a file-compressed bag's stored file)."""
    f = open_regular(path, "no such file")
    try:
        check_summary_crc(f)
        f.seek(0)
    except McapError as exc:
        f.close()
        raise PipelineError(f"{name or path}: cannot read the bag ({exc})") from None
    except BaseException:
        f.close()
        raise
    return f


def read_error(path: Path, exc: BaseException, name: Path | None = None) -> PipelineError:
    """The one-line error for a bag file the mcap library's readers failed on: they report a
    damaged chunk as a zstandard or struct error, so the file is read again, chunk by chunk, to
    name the damage and where it is (a chunk: its offset and the topics of its messages)."""
    try:
        with open_file(path) as f:
            where = find_damage(f)
    except (PipelineError, OSError):
        where = None
    return PipelineError(f"{name or path}: cannot read the bag ({where or f'{type(exc).__name__}: {first_line(exc)}'})")


# --- the bag's files -------------------------------------------------------------------------


def bag_files(bag: Path) -> list[Path]:
    """The stored files of a bag, in order: the file itself, or a rosbag2 folder's split files
    (:func:`pipeline.sources.bag_storage.layout`, which says which folders are taken)."""
    return list(bag_storage.layout(Path(bag)).files)


def digest(files: list[Path]) -> str:
    """sha256 of the bag's files, read in order as one stream (a single file: its own sha256)."""
    h = hashlib.sha256()
    for p in files:
        with open(p, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def simulation(bag: bag_storage.Bag) -> dict[str, Any] | None:
    """The simulator's settings, when the bag has them (its MCAP metadata record ``simulation``,
    or its metadata.yaml's custom_data ``pipeline.simulation``), checked where the ingest uses
    them (robot, exercise, stiffness)."""
    where = bag.files[0]
    record = bag.metadata_records.get("simulation")
    if record is None and SIMULATION_KEY in bag.layout.custom_data:
        where = bag.layout.path / "metadata.yaml"
        try:
            doc = json.loads(bag.layout.custom_data[SIMULATION_KEY])
        except (ValueError, RecursionError):
            raise PipelineError(f"{where}: custom_data {SIMULATION_KEY} is not valid JSON") from None
        if not isinstance(doc, dict):
            raise PipelineError(f"{where}: custom_data {SIMULATION_KEY} is not a JSON object")
        record = {k: json.dumps(v) for k, v in doc.items()}
    if record is None:
        return None
    settings = {}
    for key, text in record.items():
        try:
            settings[key] = json.loads(text)
        except (ValueError, RecursionError):
            raise PipelineError(f"{where}: metadata simulation.{key} is not valid JSON") from None
    _check_simulation(where, settings)
    return settings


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

    def decode(self, schema: Any, encoding: str, data: bytes) -> Any:
        """The message decoded (mcap_ros2's dynamic message object); a ValueError when it cannot
        be (no decoder, a definition that does not parse, or an LBRState payload not of its
        branch's size)."""
        if schema.id in self.failed:
            raise self.failed[schema.id].with_traceback(None)
        try:
            # The vendored rosidl parser prints each bad line to stderr before it raises: the
            # reason goes into the one-line error instead, and once per schema, not per message.
            with contextlib.redirect_stderr(io.StringIO()):
                decoder = self.factory.decoder_for(encoding, schema)
        except Exception as exc:  # the parser raises its own exception types
            self.failed[schema.id] = exc
            raise
        if decoder is None:
            raise ValueError(f"no ROS 2 decoder for encoding {encoding!r}, schema encoding "
                             f"{getattr(schema, 'encoding', None)!r}")
        if schema.name == messages.LBR_STATE:
            branch = self.branches.setdefault(schema.id, lbr_state_branch(schema.data.decode()))
            size = messages.LBR_STATE_SIZES.get(branch)
            if size is not None and len(data) not in (size, size + 4):
                raise ValueError(f"payload of {len(data)} bytes, the stored {branch} definition takes {size}")
        return decoder(data)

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
