"""Robot sessions from ROS 2 bags as ``ros2 bag record -s mcap`` writes them, read without ROS.

A bag is one .mcap file or a rosbag2 folder: ``metadata.yaml`` (``rosbag2_bagfile_information``)
lists the split files in ``relative_file_paths``, in order; they are read as one stream. A folder
without metadata.yaml is taken only when its .mcap files are exactly rosbag2's own split names,
``<folder>_0.mcap``, ``<folder>_1.mcap`` ... with no number missing (then in that order);
anything else is an error naming the folder, since a folder of unrelated bags read as one stream
would be wrong without saying so.

Topics (the stack's, under ``/<robot_name>/``; names from the session config):
``joint_states`` (sensor_msgs/JointState: the joint angles; its ``effort`` is the *measured*
torque, gravity included, and is never used as an external torque), ``state``
(lbr_fri_idl/LBRState: measured joint positions and the external joint torques) and
``force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped in ``<robot_name>_link_ee``:
the driver's estimate of the external wrench at the flange, or a real sensor's). When the
session's topics are absent and the bag holds ``/<name>/joint_states`` or ``/<name>/state`` of one
other ``<name>``, that is taken as the robot_name (topics, joint names ``<name>_A1``.., frame).

Each message is decoded with the definition the bag stores (one decoder per schema of each
file). A message that cannot be decoded is counted per topic with the first reason; more than
``UNDECODABLE_LIMIT`` of a topic's messages is an error, fewer a warning in the recording's
metadata (``warnings``, printed by ``pipeline ingest ros2``). LBRState's stored definition is
matched by its field names to a branch of lbr_fri_idl (``fri-1``, ``fri-2``, else ``other``),
and a payload whose size is not that branch's is undecodable.

Time is the ROS clock: the header stamps of joint_states and wrench, and for LBRState the bag's
log time (its ``time_stamp_sec``/``_nano_sec`` are the KUKA controller's own clock, not the
ROS clock), less the median receive latency against the joint stamps when that is under one
period (:func:`_to_cycle_time`); all relative to the session's first sample on any topic. The rate is measured from the joint stamps (median
period); a configured ``rate_hz`` that differs by more than ``RATE_TOLERANCE`` is an error.

What the ingest also checks and reports: schemas that are not the expected message types
(errors); other topics (listed, ignored); stamps that go backwards or repeat (duplicates are
dropped, counted); samples dropped by the driver (gaps of more than 1.5 periods, counted); a
gap longer than the session's ``max_gap_s`` (an error naming the topic and the time).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import data, model
from ..channel import Channel
from ..errors import PipelineError
from ..recording import Provenance, create
from ..robot import messages
from ..robot.channels import EXTERNAL_TORQUE, JOINT_POSITION, RAW, WRENCH
from ..robot.lbr import JOINTS
from ..robot.session import Session

INGEST_VERSION = "2"
EXPECTED = {"joint_states": messages.JOINT_STATE, "wrench": messages.WRENCH_STAMPED, "state": messages.LBR_STATE}
MCAP_MAGIC = b"\x89MCAP0\r\n"
# Above this share of a topic's messages undecodable, the topic is broken, not a sample lost.
UNDECODABLE_LIMIT = 0.02
RATE_TOLERANCE = 0.02  # relative: measured against configured rate_hz


# --- the bag's files -------------------------------------------------------------------------


def bag_files(bag: Path) -> list[Path]:
    """The MCAP files of a bag, in order: the file itself, or a rosbag2 folder's split files."""
    if bag.is_file():
        return [bag]
    if not bag.is_dir():
        raise PipelineError(f"{bag}: no such bag")
    meta_path = bag / "metadata.yaml"
    if meta_path.is_file():
        files = _files_from_metadata(bag, meta_path)
    else:
        found = sorted(bag.glob("*.mcap"))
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
        with open(p, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise PipelineError(f"{p}: listed in the bag {bag.name} but not an MCAP file")
    return files


def _files_from_metadata(bag: Path, meta_path: Path) -> list[Path]:
    import yaml

    try:
        doc = yaml.safe_load(meta_path.read_text())
    except yaml.YAMLError as exc:
        raise PipelineError(f"{meta_path}: not valid YAML ({str(exc).splitlines()[0]})") from None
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
    files = [bag / str(p) for p in paths]
    missing = [p.name for p in files if not p.is_file()]
    if missing:
        raise PipelineError(f"{meta_path}: lists {missing[0]}, which is not in {bag}"
                            f"{f' ({len(missing)} files missing)' if len(missing) > 1 else ''}")
    return files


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


# --- reading ----------------------------------------------------------------------------------


def _scan(files: list[Path], where: str) -> dict[str, str]:
    """topic -> schema name over every file (each split file has its own schema records)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    topics: dict[str, str] = {}
    for path in files:
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, ValueError, EOFError, OSError) as exc:
            raise PipelineError(f"{path}: cannot read the bag ({type(exc).__name__}: {_first_line(exc)})") from None
        if summary is None:
            raise PipelineError(f"{path}: not a complete MCAP file (no summary: truncated?)")
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            if topics.setdefault(ch.topic, name) != name:
                raise PipelineError(f"{where}: topic {ch.topic} has schema {topics[ch.topic]} in one file and {name} in "
                                    f"{path.name}")
    return topics


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


class _Decoders:
    """One decoder per schema of one file, the definition being the one the file stores; for
    LBRState also the branch, and the payload size that branch has."""

    def __init__(self):
        from mcap_ros2.decoder import DecoderFactory

        self.factory = DecoderFactory()
        self.branches: dict[int, str] = {}

    def decode(self, schema, channel, message):
        decoder = self.factory.decoder_for(channel.message_encoding, schema)
        if decoder is None:
            raise ValueError(f"no ROS 2 decoder for encoding {channel.message_encoding!r}, schema encoding "
                             f"{getattr(schema, 'encoding', None)!r}")
        if schema.name == messages.LBR_STATE:
            branch = self.branches.setdefault(schema.id, lbr_state_branch(schema.data.decode()))
            size = messages.LBR_STATE_SIZES.get(branch)
            if size is not None and len(message.data) not in (size, size + 4):
                raise ValueError(f"payload of {len(message.data)} bytes, the stored {branch} definition takes {size}")
        return decoder(message.data)


def _read(files: list[Path], where: str, session: Session, present: dict[str, str]):
    """Rows per kind, and per topic the count of messages and of undecodable ones."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    kinds = {topic: kind for kind, topic in present.items()}
    names = session.joint_names
    orders: dict[tuple, list[int]] = {}
    rows: dict[str, list] = {"joint_states": [], "wrench": [], "state_joints": [], "state_torque": []}
    counts = {t: {"messages": 0, "undecodable": 0, "reason": ""} for t in kinds}
    branches: set[str] = set()
    for path in files:
        decoders = _Decoders()
        try:
            with open(path, "rb") as f:
                for schema, channel, message in make_reader(f).iter_messages(topics=list(kinds), log_time_order=True):
                    topic = channel.topic
                    kind = kinds[topic]
                    count = counts[topic]
                    count["messages"] += 1
                    try:
                        m = decoders.decode(schema, channel, message)
                        if kind == "state":
                            branches.add(decoders.branches[schema.id])
                            row = (list(m.measured_joint_position), list(m.external_torque))
                        elif kind == "joint_states":
                            key = tuple(m.name)
                            if key not in orders:
                                orders[key] = _joint_order(key, names, topic, where)
                            row = [m.position[k] for k in orders[key]]
                        else:
                            if m.header.frame_id not in ("", session.link_ee_frame):
                                raise PipelineError(f"{where}: topic {topic} is in frame {m.header.frame_id!r}, expected "
                                                    f"{session.link_ee_frame} (the flange)")
                            w = m.wrench
                            row = [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]
                    except PipelineError:
                        raise
                    except Exception as exc:  # the payload, not our code: count it, never drop it silently
                        count["undecodable"] += 1
                        count["reason"] = count["reason"] or f"{type(exc).__name__}: {_first_line(exc)}"[:160]
                        continue
                    if kind == "state":
                        # The controller stamps LBRState with its own clock; the log time is on the
                        # ROS clock the other topics' header stamps use.
                        rows["state_joints"].append((message.log_time, row[0]))
                        rows["state_torque"].append((message.log_time, row[1]))
                    else:
                        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                        rows[kind].append((stamp, row))
        except PipelineError:
            raise
        except (McapError, ValueError, KeyError, EOFError, OSError) as exc:
            raise PipelineError(f"{path}: cannot read the bag ({type(exc).__name__}: {_first_line(exc)})") from None
    return rows, counts, branches


def _joint_order(found: tuple, names: tuple[str, ...], topic: str, where: str) -> list[int]:
    """Indices of A1..A7 in a JointState's names: ``<robot_name>_A1`` .., or bare ``A1`` .."""
    order = []
    for full, bare in zip(names, JOINTS):
        if full in found:
            order.append(found.index(full))
        elif bare in found:
            order.append(found.index(bare))
        else:
            raise PipelineError(f"{where}: topic {topic} has no joint {full} (names: {', '.join(found) or 'none'}; "
                                f"set robot_name in the session config)")
    return order


def _clean(where: str, topic: str, rows: list, max_gap_s: float):
    """Sorted by stamp, duplicates dropped; counts of what was found; error on a long gap."""
    if len(rows) < 2:
        raise PipelineError(f"{where}: topic {topic} has {len(rows)} messages")
    stamps = np.array([r[0] for r in rows], dtype=np.int64)
    values = np.array([r[1] for r in rows], dtype=float)
    backwards = int((np.diff(stamps) < 0).sum())
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], values[order]
    keep = np.r_[True, np.diff(stamps) > 0]
    duplicates = int((~keep).sum())
    stamps, values = stamps[keep], values[keep]
    if len(stamps) < 2:
        raise PipelineError(f"{where}: topic {topic} has {len(rows)} messages but only {len(stamps)} distinct stamps")
    gaps = np.diff(stamps) / 1e9
    period = float(np.median(gaps))
    if gaps.max() > max_gap_s:
        i = int(np.argmax(gaps))
        raise PipelineError(f"{where}: topic {topic} has a gap of {gaps[i]:.3f} s at t = {(stamps[i] - stamps[0]) / 1e9:.3f} s "
                            f"(longer than the session's max_gap_s {max_gap_s:g} s)")
    dropped = int(np.sum(np.round(gaps / period) - 1)[()]) if period > 0 else 0
    return stamps, values, {"messages": len(rows), "backwards": backwards, "duplicates": duplicates,
                            "dropped": max(dropped, 0), "rate_hz": round(1.0 / period, 3)}


def _to_cycle_time(log_ns: np.ndarray, cycle_ns: np.ndarray) -> tuple[np.ndarray, float]:
    """LBRState's log times moved onto the controller cycles' ROS-clock time: the state is
    published in the same controller_manager update as joint_states (whose stamp is that
    update's time) and received a transport latency later. The latency (the log time less the
    latest joint stamp before it) is taken as its median, and only when that is under one period
    (else the pairing is ambiguous and the log time is kept). Returns (times, latency ms)."""
    k = np.searchsorted(cycle_ns, log_ns, side="right") - 1
    ok = k >= 0
    if not ok.any():
        return log_ns, 0.0
    latency = float(np.median(log_ns[ok] - cycle_ns[k[ok]]))
    period = float(np.median(np.diff(cycle_ns)))
    if not 0 <= latency < period:
        return log_ns, 0.0
    return log_ns - int(round(latency)), round(latency / 1e6, 4)


def _digest(files: list[Path]) -> str:
    """sha256 of the bag's files, read in order as one stream (a single file: its own sha256)."""
    h = hashlib.sha256()
    for p in files:
        with open(p, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def _simulation(files: list[Path]) -> dict | None:
    """The simulator's settings (its MCAP metadata record ``simulation``), when the bag has one."""
    from mcap.reader import make_reader

    for p in files:
        with open(p, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == "simulation":
                    return {k: json.loads(v) for k, v in m.metadata.items()}
    return None


def recording_name(bag: str | Path) -> str:
    """A bag's recording name: the file's stem, or the rosbag2 folder's name."""
    bag = Path(bag)
    return bag.name if bag.is_dir() else bag.stem


def ingest(bag: str | Path, out_dir: str | Path, session: Session | None = None, overwrite: bool = False) -> Path:
    bag = Path(bag)
    channels, meta, prov = read_session(bag, session)
    out = Path(out_dir) / f"{recording_name(bag)}.mcap"
    create(out, channels, meta, prov, overwrite=overwrite)
    return out


def _session_from_simulation(session: Session | None, simulation: dict | None, where: str) -> Session:
    """The session: the config's, or the defaults with the simulator's robot model."""
    robot = (simulation or {}).get("robot")
    if session is None:
        session = Session()
        if robot and robot != session.robot:
            session = Session.from_dict({"robot": robot}, where)
    elif robot and robot != session.robot:
        raise PipelineError(f"{where}: simulated with robot {robot}, but the session config says {session.robot}")
    return session


def read_session(bag: str | Path, session: Session | None = None) -> tuple[list[Channel], dict, Provenance]:
    """The raw channels, metadata and provenance of a session bag (file or rosbag2 folder),
    checked as described above (what ``ingest`` writes, and what live mode replays).
    ``session`` None: the defaults, with the robot model of a simulated bag."""
    bag = Path(bag)
    files = bag_files(bag)
    where = str(bag)
    topics = _scan(files, where)
    simulation = _simulation(files)
    configured = _session_from_simulation(session, simulation, where)
    session = recognise_robot_name(configured, topics, where)
    wanted = {"joint_states": session.joint_states_topic, "wrench": session.wrench_topic, "state": session.state_topic}
    present, others = {}, []
    for topic, schema in sorted(topics.items()):
        kind = next((k for k, t in wanted.items() if t == topic), None)
        if kind is None:
            others.append(topic)
            continue
        if schema != EXPECTED[kind]:
            raise PipelineError(f"{where}: topic {topic} has schema {schema or 'none'}, expected {EXPECTED[kind]}")
        present[kind] = topic
    listing = ", ".join(sorted(topics)) or "none"
    if "joint_states" not in present and "state" not in present:
        raise PipelineError(f"{where}: topic {session.joint_states_topic} is missing, and so is {session.state_topic} "
                            f"(topics: {listing})")
    if "wrench" not in present and "state" not in present:
        raise PipelineError(f"{where}: topic {session.wrench_topic} is missing, and so is {session.state_topic} "
                            f"(external torques; topics: {listing})")
    rows, counts, branches = _read(files, where, session, present)
    warnings = []
    for topic, c in counts.items():
        if c["undecodable"]:
            share = c["undecodable"] / max(c["messages"], 1)
            text = (f"topic {topic}: {c['undecodable']} of {c['messages']} messages cannot be decoded with the bag's "
                    f"definition ({c['reason']})")
            if share > UNDECODABLE_LIMIT:
                raise PipelineError(f"{where}: {text}: more than {UNDECODABLE_LIMIT:.0%}, not a bag to trust")
            warnings.append(text)
    if len(branches) > 1:
        raise PipelineError(f"{where}: topic {session.state_topic} is stored with LBRState definitions of "
                            f"{' and '.join(sorted(branches))} in different files")
    branch = next(iter(branches), "")
    if branch and session.lbr_state not in ("auto", branch):
        warnings.append(f"topic {session.state_topic}: the bag stores the {branch} LBRState definition, the session "
                        f"says {session.lbr_state} (decoded with the bag's)")

    notes = {}
    if "joint_states" in present:
        j_t, j_v, notes[session.joint_states_topic] = _clean(where, session.joint_states_topic, rows["joint_states"],
                                                            session.max_gap_s)
        joint_source = session.joint_states_topic
    else:
        j_t, j_v, notes[session.state_topic] = _clean(where, session.state_topic, rows["state_joints"], session.max_gap_s)
        joint_source = session.state_topic
    rate = notes[joint_source]["rate_hz"]
    if session.rate_hz > 0 and abs(rate - session.rate_hz) > RATE_TOLERANCE * session.rate_hz:
        raise PipelineError(f"{where}: topic {joint_source} runs at {rate:g} Hz (from its stamps), the session's rate_hz "
                            f"is {session.rate_hz:g} Hz")
    starts = [j_t[0]]
    if "wrench" in present:
        w_t, w_v, w_report = _clean(where, session.wrench_topic, rows["wrench"], session.max_gap_s)
        notes[session.wrench_topic] = w_report
        starts.append(w_t[0])
    if "state" in present:
        s_t, s_v, s_report = _clean(where, session.state_topic, rows["state_torque"], session.max_gap_s)
        if "joint_states" in present:
            s_t, s_report["receive_latency_ms"] = _to_cycle_time(s_t, j_t)
        notes.setdefault(session.state_topic, s_report)
        starts.append(s_t[0])
    for topic, c in counts.items():
        if topic in notes:
            notes[topic]["undecodable"] = c["undecodable"]
    t0 = min(starts)  # the session's clock starts with its first sample on any topic

    def raw(topic, t, v, rate_hz, source_topic, **extra):
        spec = RAW[topic]
        attrs = {**spec.attrs(rate_hz, source_topic), **extra}
        return Channel(topic, spec.schema, spec.names, spec.units, t - t0, v, attrs)

    channels = [raw(JOINT_POSITION, j_t, j_v, rate, joint_source)]
    if "wrench" in present:
        channels.append(raw(WRENCH, w_t, w_v, w_report["rate_hz"], session.wrench_topic, frame=session.link_ee_frame))
    if "state" in present:
        channels.append(raw(EXTERNAL_TORQUE, s_t, s_v, s_report["rate_hz"], session.state_topic, lbr_state=branch,
                            time_axis="bag log time (ROS clock) less the median receive latency "
                                      "(LBRState's own stamps are the controller's clock)"))
    model_file = model.MODEL_2KG if session.load == "2kg" else model.MODEL_NO_LOAD
    bag_sha = _digest(files)
    sim = simulation or {}
    exercise = session.exercise or str(sim.get("exercise", ""))
    stiffness = session.stiffness_n_per_m or float(sim.get("stiffness", 0.0) or 0.0)
    meta = {"recording": {
        "dataset": "robot", "trial": recording_name(bag), "task": "robot session", "load": session.load,
        "model_file": model_file, "model_sha256": model.sha256_file(data.path(model_file)),
        "source_bag": bag.name, "source_bag_sha256": bag_sha,
        "source_files": json.dumps([p.name for p in files]),
        "session": json.dumps(asdict(session)), "topic_report": json.dumps(notes),
        "ignored_topics": json.dumps(others), "start_stamp_ns": str(int(t0)),
        "exercise": exercise, "stiffness_n_per_m": f"{stiffness:g}" if stiffness > 0 else "",
        "robot": session.robot, "robot_name": session.robot_name, "lbr_state": branch, "rate_hz": f"{rate:g}",
        "robot_name_from": "session" if session.robot_name == configured.robot_name else
                           f"the bag's topics (the session's {configured.robot_name!r} has none)",
        "warnings": json.dumps(warnings),
        "notes": "; ".join(f"{t}: {r['messages']} messages, {r['duplicates']} duplicates, {r['backwards']} out of order, "
                           f"{r['dropped']} dropped, {r.get('undecodable', 0)} undecodable" for t, r in notes.items()),
    }}
    if simulation:
        meta["recording"]["simulation"] = json.dumps(simulation)
        meta["recording"]["task"] = f"simulated {simulation.get('exercise', '')}, K = {simulation.get('stiffness', '')} N/m"
    elif exercise:
        meta["recording"]["task"] = f"{exercise}, K = {meta['recording']['stiffness_n_per_m'] or '?'} N/m"
    prov = Provenance("ingest.ros2", INGEST_VERSION, {"bag": bag.name, "session": asdict(session)},
                      hashlib.sha256(json.dumps(asdict(session), sort_keys=True, default=str).encode()).hexdigest()[:16],
                      {"@bag": bag_sha}, {})
    return channels, meta, prov
