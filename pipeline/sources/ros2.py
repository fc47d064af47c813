"""Robot sessions from ROS 2 MCAP bags (``ros2 bag record -s mcap``), read without ROS.

Topics (names from the session config): ``/lbr/joint_states`` (sensor_msgs/JointState: the
iiwa's joint angles) and ``/lbr/force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped
in ``lbr_link_ee``: the external wrench on the robot at the flange). Time is the messages' header
stamps, relative to the first joint state.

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
from ..robot.iiwa import JOINTS
from ..robot.session import Session

INGEST_VERSION = "1"
EXPECTED = {"joint_states": "sensor_msgs/msg/JointState", "wrench": "geometry_msgs/msg/WrenchStamped"}
JOINT_TOPIC = "/robot/joint_position"
WRENCH_TOPIC = "/robot/wrench"


def _read(bag: Path, session: Session):
    from mcap.exceptions import McapError
    from mcap_ros2.reader import read_ros2_messages

    wanted = {session.joint_states_topic: "joint_states", session.wrench_topic: "wrench"}
    seen_schemas: dict[str, str] = {}
    others: set[str] = set()
    rows: dict[str, list] = {"joint_states": [], "wrench": []}
    try:
        from mcap.reader import make_reader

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
                seen_schemas[ch.topic] = name
            else:
                others.add(ch.topic)
        missing = [t for t in wanted if t not in seen_schemas]
        if missing:
            raise PipelineError(f"{bag}: topic {missing[0]} is missing (topics: {', '.join(sorted(seen_schemas) + sorted(others)) or 'none'})")
        for msg in read_ros2_messages(str(bag), topics=list(wanted), log_time_order=True):
            kind = wanted[msg.channel.topic]
            m = msg.ros_msg
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            if kind == "joint_states":
                order = [list(m.name).index(f"lbr_{j}") if f"lbr_{j}" in m.name else list(m.name).index(j) for j in JOINTS]
                rows[kind].append((stamp, [m.position[k] for k in order]))
            else:
                w = m.wrench
                rows[kind].append((stamp, [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]))
    except PipelineError:
        raise
    except (McapError, ValueError, KeyError, IndexError, EOFError, OSError) as exc:
        raise PipelineError(f"{bag}: cannot read the bag ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    return rows, sorted(others), simulation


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
    if not bag.is_file():
        raise PipelineError(f"{bag}: no such bag")
    session = session or Session()
    rows, others, simulation = _read(bag, session)
    j_t, j_v, j_report = _clean(bag, session.joint_states_topic, rows["joint_states"], session.max_gap_s)
    w_t, w_v, w_report = _clean(bag, session.wrench_topic, rows["wrench"], session.max_gap_s)
    t0 = j_t[0]
    model_file = model.MODEL_2KG if session.load == "2kg" else model.MODEL_NO_LOAD
    sha = model.sha256_file(data.path(model_file))
    bag_sha = hashlib.sha256(bag.read_bytes()).hexdigest()
    rate = j_report["rate_hz"]
    channels = [
        Channel(JOINT_TOPIC, "pipeline.GeneralizedCoordinates", JOINTS, "rad", j_t - t0, j_v,
                {"sample_rate_hz": f"{rate:g}", "source_topic": session.joint_states_topic,
                 "description": "iiwa joint angles as measured"}),
        Channel(WRENCH_TOPIC, "pipeline.Wrench", ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z"),
                ("N", "N", "N", "N m", "N m", "N m"), w_t - t0, w_v,
                {"sample_rate_hz": f"{w_report['rate_hz']:g}", "frame": "lbr_link_ee", "source_topic": session.wrench_topic,
                 "description": "external wrench on the robot at the flange, flange coordinates"}),
    ]
    notes = {session.joint_states_topic: j_report, session.wrench_topic: w_report}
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
    out = Path(out_dir) / f"{bag.stem}.mcap"
    prov = Provenance("ingest.ros2", INGEST_VERSION, {"bag": bag.name, "session": asdict(session)},
                      hashlib.sha256(json.dumps(asdict(session), sort_keys=True, default=str).encode()).hexdigest()[:16],
                      {"@bag": bag_sha}, {})
    create(out, channels, meta, prov, overwrite=overwrite)
    return out
