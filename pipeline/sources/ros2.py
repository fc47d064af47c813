"""Robot sessions from ROS 2 MCAP bags (``ros2 bag record -s mcap``), read without ROS.

Topics (names from the session config): ``/lbr/joint_states`` (sensor_msgs/JointState: the
iiwa's joint angles), ``/lbr/force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped in
``lbr_link_ee``: the external wrench on the robot at the flange) and ``/lbr/state``
(lbr_fri_idl/LBRState: measured joint positions, external joint torques). Joint angles come from
joint_states, or from the state when there is no joint_states; the wrench topic and the external
torques are both kept when present (the forces stage prefers the wrench). Time is the messages'
stamps, relative to the first joint sample.

What the ingest checks and reports: missing known topics and schemas that are not the expected
message types (errors); other topics (listed, ignored); stamps that go backwards or repeat
(duplicates are dropped, counted); samples dropped by the driver (gaps of more than 1.5 periods,
counted); a gap longer than the session's ``max_gap_s`` (an error naming the topic and the time).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import data, model
from ..channel import Channel
from ..errors import PipelineError
from ..recording import Provenance, create
from ..robot.channels import EXTERNAL_TORQUE, JOINT_POSITION, RAW, WRENCH
from ..robot.lbr import JOINTS
from ..robot.session import Session

INGEST_VERSION = "1"
EXPECTED = {"joint_states": "sensor_msgs/msg/JointState", "wrench": "geometry_msgs/msg/WrenchStamped",
            "state": "lbr_fri_idl/msg/LBRState"}


def _read(bag: Path, session: Session):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages

    wanted = {session.joint_states_topic: "joint_states", session.wrench_topic: "wrench", session.state_topic: "state"}
    session_frame = "lbr_link_ee"
    present: dict[str, str] = {}
    others: set[str] = set()
    rows: dict[str, list] = {"joint_states": [], "wrench": [], "state_joints": [], "state_torque": []}
    try:
        with open(bag, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            simulation = {m.name: dict(m.metadata) for m in reader.iter_metadata()}.get("simulation") if summary else None
        if summary is None:
            raise PipelineError(f"{bag}: not a complete MCAP file (no summary: truncated?)")
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            if ch.topic in wanted:
                want = EXPECTED[wanted[ch.topic]]
                if name != want:
                    raise PipelineError(f"{bag}: topic {ch.topic} has schema {name or 'none'}, expected {want}")
                present[wanted[ch.topic]] = ch.topic
            else:
                others.add(ch.topic)
        listing = ", ".join(sorted(present.values()) + sorted(others)) or "none"
        if "joint_states" not in present and "state" not in present:
            raise PipelineError(f"{bag}: topic {session.joint_states_topic} is missing, and so is {session.state_topic} "
                                f"(topics: {listing})")
        if "wrench" not in present and "state" not in present:
            raise PipelineError(f"{bag}: topic {session.wrench_topic} is missing, and so is {session.state_topic} "
                                f"(external torques; topics: {listing})")
        for msg in read_ros2_messages(str(bag), topics=list(present.values()), log_time_order=True):
            kind = wanted[msg.channel.topic]
            m = msg.ros_msg
            if kind == "state":
                # The controller stamps LBRState with its own clock; the bag's log time is on the
                # ROS clock the other topics' header stamps use.
                stamp = msg.log_time_ns
                rows["state_joints"].append((stamp, list(m.measured_joint_position)))
                rows["state_torque"].append((stamp, list(m.external_torque)))
                continue
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            if kind == "joint_states":
                names = list(m.name)
                order = [names.index(f"lbr_{j}") if f"lbr_{j}" in names else names.index(j) for j in JOINTS]
                rows[kind].append((stamp, [m.position[k] for k in order]))
            else:
                if m.header.frame_id not in ("", "lbr_link_ee", session_frame):
                    raise PipelineError(f"{bag}: topic {msg.channel.topic} is in frame {m.header.frame_id!r}, "
                                        f"expected lbr_link_ee (the flange)")
                w = m.wrench
                rows[kind].append((stamp, [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]))
    except PipelineError:
        raise
    except (McapError, ValueError, KeyError, IndexError, EOFError, OSError, AttributeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise PipelineError(f"{bag}: cannot read the bag ({type(exc).__name__}: {first})") from None
    return rows, present, sorted(others), simulation


def _clean(bag: Path, topic: str, rows: list, max_gap_s: float):
    """Sorted by stamp, duplicates dropped; counts of what was found; error on a long gap."""
    if len(rows) < 2:
        raise PipelineError(f"{bag}: topic {topic} has {len(rows)} messages")
    stamps = np.array([r[0] for r in rows], dtype=np.int64)
    values = np.array([r[1] for r in rows], dtype=float)
    backwards = int((np.diff(stamps) < 0).sum())
    order = np.argsort(stamps, kind="stable")
    stamps, values = stamps[order], values[order]
    keep = np.r_[True, np.diff(stamps) > 0]
    duplicates = int((~keep).sum())
    stamps, values = stamps[keep], values[keep]
    if len(stamps) < 2:
        raise PipelineError(f"{bag}: topic {topic} has {len(rows)} messages but only {len(stamps)} distinct stamps")
    gaps = np.diff(stamps) / 1e9
    period = float(np.median(gaps))
    if gaps.max() > max_gap_s:
        i = int(np.argmax(gaps))
        raise PipelineError(f"{bag}: topic {topic} has a gap of {gaps[i]:.3f} s at t = {(stamps[i] - stamps[0]) / 1e9:.3f} s "
                            f"(longer than the session's max_gap_s {max_gap_s:g} s)")
    dropped = int(np.sum(np.round(gaps / period) - 1)[()]) if period > 0 else 0
    return stamps, values, {"messages": len(rows), "backwards": backwards, "duplicates": duplicates,
                            "dropped": max(dropped, 0), "rate_hz": round(1.0 / period, 3)}


def ingest(bag: str | Path, out_dir: str | Path, session: Session | None = None, overwrite: bool = False) -> Path:
    bag = Path(bag)
    channels, meta, prov = read_session(bag, session)
    out = Path(out_dir) / f"{bag.stem}.mcap"
    create(out, channels, meta, prov, overwrite=overwrite)
    return out


def read_session(bag: str | Path, session: Session | None = None) -> tuple[list[Channel], dict, Provenance]:
    """The raw channels, metadata and provenance of a session bag, checked as described above
    (what ``ingest`` writes, and what live mode replays)."""
    bag = Path(bag)
    if bag.is_dir():
        raise PipelineError(f"{bag}: is a bag folder; pass its .mcap file(s): {', '.join(p.name for p in sorted(bag.glob('*.mcap'))) or 'none'}")
    if not bag.is_file():
        raise PipelineError(f"{bag}: no such bag")
    session = session or Session()
    rows, present, others, simulation = _read(bag, session)
    notes = {}
    if "joint_states" in present:
        j_t, j_v, notes[session.joint_states_topic] = _clean(bag, session.joint_states_topic, rows["joint_states"], session.max_gap_s)
        joint_source = session.joint_states_topic
    else:
        j_t, j_v, notes[session.state_topic] = _clean(bag, session.state_topic, rows["state_joints"], session.max_gap_s)
        joint_source = session.state_topic
    j_report = notes[joint_source]
    model_file = model.MODEL_2KG if session.load == "2kg" else model.MODEL_NO_LOAD
    sha = model.sha256_file(data.path(model_file))
    with open(bag, "rb") as f:
        bag_sha = hashlib.file_digest(f, "sha256").hexdigest()
    rate = j_report["rate_hz"]
    starts = [j_t[0]]
    if "wrench" in present:
        w_t, w_v, w_report = _clean(bag, session.wrench_topic, rows["wrench"], session.max_gap_s)
        notes[session.wrench_topic] = w_report
        starts.append(w_t[0])
    if "state" in present:
        s_t, s_v, s_report = _clean(bag, session.state_topic, rows["state_torque"], session.max_gap_s)
        notes.setdefault(session.state_topic, s_report)
        starts.append(s_t[0])
    t0 = min(starts)  # the session's clock starts with its first sample on any topic
    def raw(topic, t, v, rate_hz, source_topic):
        spec = RAW[topic]
        return Channel(topic, spec.schema, spec.names, spec.units, t - t0, v, spec.attrs(rate_hz, source_topic))

    channels = [raw(JOINT_POSITION, j_t, j_v, rate, joint_source)]
    if "wrench" in present:
        channels.append(raw(WRENCH, w_t, w_v, w_report["rate_hz"], session.wrench_topic))
    if "state" in present:
        channels.append(raw(EXTERNAL_TORQUE, s_t, s_v, s_report["rate_hz"], session.state_topic))
    meta = {"recording": {
        "dataset": "robot", "trial": bag.stem, "task": "robot session", "load": session.load,
        "model_file": model_file, "model_sha256": sha, "source_bag": bag.name, "source_bag_sha256": bag_sha,
        "session": json.dumps(asdict(session)), "topic_report": json.dumps(notes),
        "ignored_topics": json.dumps(others), "start_stamp_ns": str(int(t0)),
        "notes": "; ".join(f"{t}: {r['messages']} messages, {r['duplicates']} duplicates, {r['backwards']} out of order, "
                           f"{r['dropped']} dropped" for t, r in notes.items()),
    }}
    if simulation:
        settings = {k: json.loads(v) for k, v in simulation.items()}
        meta["recording"]["simulation"] = json.dumps(settings)
        meta["recording"]["task"] = f"simulated {settings.get('exercise', '')}, K = {settings.get('stiffness', '')} N/m"
    prov = Provenance("ingest.ros2", INGEST_VERSION, {"bag": bag.name, "session": asdict(session)},
                      hashlib.sha256(json.dumps(asdict(session), sort_keys=True, default=str).encode()).hexdigest()[:16],
                      {"@bag": bag_sha}, {})
    return channels, meta, prov
