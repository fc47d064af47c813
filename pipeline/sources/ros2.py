"""Robot sessions from ROS 2 bags as rosbag2 records them, read without ROS: the raw robot
channels of a session, checked, with the recording's metadata and provenance.

A bag is a .mcap or .db3 file or a rosbag2 folder, compressed or not, whose split files are read
as one stream (:mod:`pipeline.sources.bag_storage`, which also says which folders are taken).
The stack's conventions of every release and of rolling are read: joint names with and without
the ``<robot_name>_`` prefix, the wrench frame as ``<robot_name>_link_ee`` or
``<robot_name>/link_ee`` (or as the session's ``joints`` and ``wrench_frame`` say), any rate.

Topics (the stack's, under ``/<robot_name>/``; names from the session config):
``joint_states`` (sensor_msgs/JointState: the joint angles; its ``effort`` is the *measured*
torque, gravity included, and is never used as an external torque), ``state``
(lbr_fri_idl/LBRState: measured joint positions and the external joint torques) and
``force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped in ``<robot_name>_link_ee``:
the driver's estimate of the external wrench at the flange, or a real sensor's). When the
session's topics are absent and the bag holds ``/<name>/joint_states`` or ``/<name>/state`` of one
other ``<name>``, that is taken as the robot_name (topics, joint names ``<name>_A1``.., frame).

Each message is decoded with the definition the bag stores (one decoder per schema of each
file, :class:`pipeline.sources.ros2_bag.Decoders`). A message that cannot be decoded is counted per topic with the first reason; more than
``UNDECODABLE_LIMIT`` of a topic's messages is an error, fewer a warning in the recording's
metadata (``warnings``, printed by ``pipeline ingest ros2``). LBRState's stored definition is
matched by its field names to a branch of lbr_fri_idl (``fri-1``, ``fri-2``, else ``other``),
and a payload whose size is not that branch's is undecodable.

Time is the ROS clock: the header stamps of joint_states and wrench, and for LBRState the bag's
log time (its ``time_stamp_sec``/``_nano_sec`` are the KUKA controller's own clock, not the
ROS clock), less the median receive latency against the joint stamps when that is under one
period (:func:`_to_cycle_time`); all relative to the session's first sample on any topic. The
rate is :mod:`pipeline.robot.rate`'s, as live mode takes it: the joint stamps' median period, the
stack's rate when within 2 % of one; a configured ``rate_hz`` that differs by more is an error.
Each topic's report keeps the rate its stamps measure.

What the ingest also checks and reports: schemas that are not the expected message types
(errors); other topics (listed, ignored); stamps that go backwards or repeat (duplicates are
dropped, counted); samples dropped by the driver (gaps of more than 1.5 periods, counted); a
gap longer than the session's ``max_gap_s`` (an error naming the topic and the time).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np

from pipeline.models import data, model, model_input
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.recording import Provenance, Recording, create_in_windows
from pipeline.robot.channels import EXTERNAL_TORQUE, JOINT_POSITION, RAW, WRENCH
from pipeline.kernels.lbr import JOINTS
from pipeline.robot import rate as stream_rate
from pipeline.robot.session import Session
from pipeline.sources import bag_storage, ros2_bag
from pipeline.store.mcap_scan import first_line
from pipeline.sources.samples import SpooledChannel, Samples, windows
from pipeline.sources.ros2_bag import (EXPECTED, MCAP_MAGIC, bag_files, definition_fields, lbr_state_branch, recognise_robot_name)

__all__ = ["EXPECTED", "INGEST_VERSION", "MCAP_MAGIC", "UNDECODABLE_LIMIT", "bag_files",
           "definition_fields", "ingest", "lbr_state_branch", "read_session", "recognise_robot_name", "recording_name"]

INGEST_VERSION = "2"
WINDOW_S = 60.0  # the recording is written in windows of this much of the joint angles' time
# Above this share of a topic's messages undecodable, the topic is broken, not a sample lost.
UNDECODABLE_LIMIT = 0.02


# --- reading ----------------------------------------------------------------------------------


# Per kind, the (stamp ns, values) samples; LBRState's kinds "state_joints"/"state_torque" by log time.
Rows: TypeAlias = dict[str, Samples]
Counts: TypeAlias = dict[str, dict[str, Any]]  # per topic: messages, undecodable, the first reason


def _read(bag: ros2_bag.bag_storage.Bag, where: str, session: Session, present: dict[str, str],
          spool: Path | None) -> tuple[Rows, Counts, set[str], dict[str, str]]:
    """Every message of the session's topics, decoded (the undecodable counted, with the index
    of the first in its file); a value that is not finite, or a joint angle beyond the arm's
    limits, is an error naming the file, the topic and the message. Also the stack's conventions
    seen (``joint_names``: the names of the first JointState; ``wrench_frame``: the first
    wrench's frame; ``unexpected_frame``: the first that is not the session's flange, whose
    meaning depends on the force source, :func:`read_session`). The samples' values are kept in
    ``spool`` (a folder; None: in memory)."""
    kinds = {topic: kind for kind, topic in present.items()}
    names = session.joint_names
    frames = session.wrench_frames
    limits = session.arm.limits + JOINT_LIMIT_SLACK_RAD
    orders: dict[tuple[str, ...], list[int]] = {}
    topic_of = {"joint_states": session.joint_states_topic, "wrench": session.wrench_topic,
                "state_joints": session.state_topic, "state_torque": session.state_topic}
    rows: Rows = {kind: Samples(f"{where}: topic {topic}", spool) for kind, topic in topic_of.items()}
    joints_from_state = "joint_states" not in present  # else LBRState's positions are not a channel
    counts: Counts = {t: {"messages": 0, "undecodable": 0, "reason": ""} for t in kinds}
    branches: set[str] = set()
    seen: dict[str, Any] = {}
    decoders, current, index = ros2_bag.Decoders(), None, dict.fromkeys(kinds, -1)
    for msg in bag.messages(kinds):
        if msg.file != current:  # schema ids are per file; indices count in each file
            decoders, current, index = ros2_bag.Decoders(), msg.file, dict.fromkeys(kinds, -1)
        topic = msg.topic
        kind = kinds[topic]
        count = counts[topic]
        count["messages"] += 1
        index[topic] += 1
        row: Any  # a kind's values: LBRState's (joints, torques), the others' list
        try:
            if msg.damage:
                raise ValueError(msg.damage)
            m = decoders.decode(msg.schema, msg.encoding, msg.data)
            if kind == "state":
                branches.add(decoders.branch(msg.schema))
                row = (list(m.measured_joint_position), list(m.external_torque))
            elif kind == "joint_states":
                key = tuple(m.name)
                if key not in orders:
                    orders[key] = _joint_order(key, session, topic, where)
                    seen.setdefault("joint_names", [key[k] for k in orders[key]])
                row = [m.position[k] for k in orders[key]]
            else:
                seen.setdefault("wrench_frame", m.header.frame_id)
                if m.header.frame_id not in frames:
                    seen.setdefault("unexpected_frame", m.header.frame_id)
                w = m.wrench
                row = [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]
        except PipelineError:
            raise
        except Exception as exc:  # the payload, not our code: count it, never drop it silently
            count["undecodable"] += 1
            count["reason"] = count["reason"] or (f"{msg.file.name} message {index[topic]}: "
                                                  f"{type(exc).__name__}: {first_line(exc)}")[:200]
            continue
        _check_finite(msg.file, topic, index[topic], kind, row, names)
        if kind != "wrench":
            _check_joint_limits(msg.file, topic, index[topic], row[0] if kind == "state" else row, limits, session)
        if kind == "state":
            # The controller stamps LBRState with its own clock; the log time is on the
            # ROS clock the other topics' header stamps use.
            if joints_from_state:
                rows["state_joints"].append(msg.log_time, row[0])
            rows["state_torque"].append(msg.log_time, row[1])
        else:
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            rows[kind].append(stamp, row)
    return rows, counts, branches, seen


# Measured joint positions stay within the URDF's limits (KUKA's software limits stop the arm a
# few degrees inside them); beyond them by more than a degree, a value is not a measurement.
JOINT_LIMIT_SLACK_RAD = np.radians(1.0)


def _check_joint_limits(path: Path, topic: str, index: int, q: Any, limits: np.ndarray, session: Session) -> None:
    values = np.asarray(q, dtype=float)
    if values.shape != limits.shape:
        return  # a count other than seven is the joint order's error
    beyond = np.flatnonzero(np.abs(values) > limits)
    if beyond.size:
        k = int(beyond[0])
        raise PipelineError(f"{path}: topic {topic}: message {index}: joint {JOINTS[k]} is at {values[k]:.6g} rad, "
                            f"beyond the {session.robot}'s limit of +-{np.degrees(limits[k] - JOINT_LIMIT_SLACK_RAD):g} "
                            f"deg (lbr_description's joint_limits.yaml): not a measured position (is the session's "
                            f"robot right?)")


_WRENCH_FIELDS = ("force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z")


def _check_finite(path: Path, topic: str, index: int, kind: str, row: Any, joints: tuple[str, ...]) -> None:
    """Refuse a message with a value that is not a finite number (NaN, infinity): a joint angle,
    a force or a torque is never missing in a raw channel (their schemas allow no null)."""
    try:
        values = np.asarray(row[0] + row[1] if kind == "state" else row, dtype=float)
    except (TypeError, ValueError):
        values = np.array([np.nan])
    bad = np.flatnonzero(~np.isfinite(values))
    if not bad.size:
        return
    k = int(bad[0])
    if kind == "state":
        field = (f"measured_joint_position[{k}]" if k < len(JOINTS) else f"external_torque[{k - len(JOINTS)}]")
    elif kind == "joint_states":
        field = f"position of {joints[k]}" if k < len(joints) else "a position"
    else:
        field = f"wrench.{_WRENCH_FIELDS[k]}" if k < len(_WRENCH_FIELDS) else "a wrench value"
    value = values[k] if values.size > k else "?"
    raise PipelineError(f"{path}: topic {topic}: message {index}: {field} is {value} (not a finite number)")


def _joint_order(found: tuple[str, ...], session: Session, topic: str, where: str) -> list[int]:
    """Indices of A1..A7 in a JointState's names: the first of the session's name sets
    (``<robot_name>_A1`` .., or bare ``A1`` ..; or the session's ``joints``) it carries whole."""
    for names in session.joint_name_sets:
        if all(n in found for n in names):
            return [found.index(n) for n in names]
    missing = next(n for n in session.joint_name_sets[0] if n not in found)
    hint = "the session's joints" if session.joints else "set robot_name, or joints, in the session config"
    raise PipelineError(f"{where}: topic {topic} has no joint {missing} (names: {', '.join(found) or 'none'}; {hint})")


def _clean(where: str, topic: str, rows: Samples,
           max_gap_s: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Sorted by stamp, duplicates dropped (the stamps, and where each one's values are among
    the samples); counts of what was found; error on a long gap."""
    if len(rows) < 2:
        raise PipelineError(f"{where}: topic {topic} has {len(rows)} messages")
    stamps = rows.stamps()
    backwards = int((np.diff(stamps) < 0).sum())
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    keep = np.r_[True, np.diff(stamps) > 0]
    duplicates = int((~keep).sum())
    stamps, index = stamps[keep], order[keep]
    if len(stamps) < 2:
        raise PipelineError(f"{where}: topic {topic} has {len(rows)} messages but only {len(stamps)} distinct stamps")
    gaps = np.diff(stamps) / 1e9
    period = float(np.median(gaps))
    if period > max_gap_s:  # every step a "gap": the setting is what is wrong, not the stream
        raise PipelineError(f"{where}: topic {topic} samples every {period:.4f} s, longer than the session's "
                            f"max_gap_s {max_gap_s:g} s: set max_gap_s in the session file above the sample period")
    if gaps.max() > max_gap_s:
        i = int(np.argmax(gaps))
        raise PipelineError(f"{where}: topic {topic} has a gap of {gaps[i]:.3f} s at t = {(stamps[i] - stamps[0]) / 1e9:.3f} s "
                            f"(longer than the session's max_gap_s {max_gap_s:g} s)")
    dropped = int(np.sum(np.round(gaps / period) - 1)) if period > 0 else 0
    return stamps, index, {"messages": len(rows), "backwards": backwards, "duplicates": duplicates,
                            "dropped": max(dropped, 0), "rate_hz": round(1.0 / period, 3)}


def _one_clock(where: str, joint_topic: str, joints: np.ndarray, others: dict[str, np.ndarray], max_gap_s: float) -> None:
    """Refuse topics whose stamps do not overlap the joint angles' (within the session's
    max_gap_s): stamped by another clock, or not of this session; a replay of them would wait
    for the difference in time, however long."""
    slack = int(max_gap_s * 1e9)
    for topic, t in others.items():
        if t[-1] < joints[0] - slack or t[0] > joints[-1] + slack:
            raise PipelineError(f"{where}: topic {topic} is stamped {t[0] / 1e9:.3f} .. {t[-1] / 1e9:.3f} s and "
                                f"{joint_topic} {joints[0] / 1e9:.3f} .. {joints[-1] / 1e9:.3f} s (ROS clock): they do "
                                f"not overlap, so they are not one session's (stamped by different clocks?)")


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


def _conventions(seen: dict[str, Any], rate_hz: float) -> dict[str, Any]:
    """Which of the stack's conventions the bag shows: the joint names (``<robot_name>_A1`` on
    rolling since 2024-10, ``A1`` in every release tag), the wrench frame (``<robot_name>_link_ee``
    on rolling, ``<robot_name>/link_ee`` in the releases) and the controller rate (100 Hz rolling's
    default, 200 Hz humble-v2.1.2's; FRI send periods 1, 2, 5, 10 ms)."""
    out: dict[str, Any] = {}
    hints = set()
    if "joint_names" in seen:
        names = seen["joint_names"]
        out["joint_names"] = "bare" if tuple(names) == JOINTS else "prefixed" if names[0].endswith("_A1") else "session"
        hints.add({"bare": "release", "prefixed": "rolling"}.get(out["joint_names"], ""))
    if "wrench_frame" in seen:
        frame = out["wrench_frame"] = seen["wrench_frame"]
        hints.add("release" if frame.endswith("/link_ee") else "rolling" if frame.endswith("_link_ee") else "")
    stack = stream_rate.stack_rate(rate_hz)
    if stack is not None:
        out["fri_send_period_ms"] = 1000.0 / stack
    hints.discard("")
    out["stack"] = ("rolling (2024-10 on)" if hints == {"rolling"} else "a release tag (humble-v2.1.2 or earlier)"
                    if hints == {"release"} else "mixed conventions" if hints else "unknown")
    return out


def recording_name(bag: str | Path) -> str:
    """A bag's recording name: the file's stem, or the rosbag2 folder's name."""
    bag = Path(bag)
    return bag.name if bag.is_dir() else Path(bag.name.removesuffix(".zstd")).stem


def ingest(bag: str | Path, out_dir: str | Path, session: Session | None = None, overwrite: bool = False) -> Path:
    bag = Path(bag)
    if session is not None and session.model:  # checked before anything is written
        try:
            model_input.check_usable(Path(session.model))
        except PipelineError as exc:
            raise exc.within("session setting 'model'") from None
    out = Path(out_dir) / f"{recording_name(bag)}.mcap"
    # The samples' values wait beside the recording (in the nearest folder there is: a bag
    # refused leaves no folder made for it).
    spool = next(p for p in (out.parent, *out.parent.parents) if p.is_dir())
    with bag_storage.Bag(bag) as stored:
        raw, meta, prov = _read_session(stored, bag, str(bag), session, spool)
    try:
        create_in_windows(out, windows(raw, WINDOW_S), meta, prov, overwrite=overwrite)
    finally:
        for ch in raw:
            ch.samples.close()
    if session is not None and session.model:
        model_input.assign(Recording.open(out), Path(session.model))  # nothing when it is the model already
    return out


def _session_from_simulation(session: Session | None, simulation: dict[str, Any] | None, where: str) -> Session:
    """The session: the config's, or the defaults with the simulator's robot model."""
    robot = (simulation or {}).get("robot")
    if session is None:
        session = Session()
        if robot and robot != session.robot:
            session = Session.from_dict({"robot": robot}, where)
    elif robot and robot != session.robot:
        raise PipelineError(f"{where}: simulated with robot {robot}, but the session config says {session.robot}")
    return session


def read_session(bag: str | Path,
                 session: Session | None = None) -> tuple[list[Channel], dict[str, dict[str, str]], Provenance]:
    """The raw channels, metadata and provenance of a session bag (file or rosbag2 folder),
    checked as described above (what ``ingest`` writes, and what live mode replays).
    ``session`` None: the defaults, with the robot model of a simulated bag."""
    bag = Path(bag)
    with bag_storage.Bag(bag) as stored:
        raw, meta, prov = _read_session(stored, bag, str(bag), session, None)
    channels = [ch.channel() for ch in raw]
    for ch in raw:
        ch.samples.close()
    return channels, meta, prov


def _read_session(stored: bag_storage.Bag, bag: Path, where: str, session: Session | None,
                  spool: Path | None) -> tuple[list[SpooledChannel], dict[str, dict[str, str]], Provenance]:
    """What :func:`read_session` reads, its channels' values still in their samples (kept in
    ``spool``, a folder, or in memory)."""
    files = list(stored.files)
    topics = stored.topics
    simulation = ros2_bag.simulation(stored)
    configured = _session_from_simulation(session, simulation, where)
    session = recognise_robot_name(configured, topics, where)
    wanted = {"joint_states": session.joint_states_topic, "wrench": session.wrench_topic, "state": session.state_topic}
    present: dict[str, str] = {}
    others: list[str] = []
    for topic, schema in sorted(topics.items()):
        kind = next((k for k, t in wanted.items() if t == topic), None)
        if kind is None:
            others.append(topic)
            continue
        if schema != EXPECTED[kind]:
            raise PipelineError(f"{where}: topic {topic} has schema {schema or 'none'}, expected {EXPECTED[kind]} "
                                f"(the session's {kind}_topic)")
        present[kind] = topic
    listing = ", ".join(sorted(topics)) or "none"
    if "joint_states" not in present and "state" not in present:
        raise PipelineError(f"{where}: topic {session.joint_states_topic} is missing, and so is {session.state_topic} "
                            f"(topics: {listing})")
    if "wrench" not in present and "state" not in present:
        raise PipelineError(f"{where}: topic {session.wrench_topic} is missing, and so is {session.state_topic} "
                            f"(external torques; topics: {listing})")
    # The samples no channel takes are closed with ``rows``; those it does, by the caller.
    rows, counts, branches, seen = _read(stored, where, session, present, spool)
    warnings = []
    if "unexpected_frame" in seen:
        frame = seen["unexpected_frame"]
        text = (f"topic {session.wrench_topic} is in frame {frame!r}, expected {' or '.join(session.wrench_frames[:-1])} "
                f"(the flange)")
        if "state" not in present or session.force_torque_sensor:  # the forces' only or chosen source
            raise PipelineError(f"{where}: {text}; set wrench_frame in the session config if that is the flange")
        # The forces come from the external torques: a wrench in a frame not known to be the
        # flange is left out (not guessed at), and the rest of the session is read.
        warnings.append(f"{text}: not ingested, the forces come from {session.state_topic} (set wrench_frame in the "
                        f"session config if that frame is the flange)")
        del present["wrench"]
        others.append(session.wrench_topic)
    shipped = sorted(t for t in present.values() if t in stored.shipped_definitions)
    if shipped:
        warnings.append(f"the bag stores no message definition for {', '.join(shipped)} (as Humble's sqlite3 "
                        f"storage records): decoded with the stack's own")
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
    j_rows = rows["joint_states" if "joint_states" in present else "state_joints"]
    joint_source = session.joint_states_topic if "joint_states" in present else session.state_topic
    j_t, j_i, notes[joint_source] = _clean(where, joint_source, j_rows, session.max_gap_s)
    measured = notes[joint_source]["rate_hz"]
    try:
        stream_rate.check(measured, joint_source, (("the session's rate_hz", session.rate_hz),))
    except PipelineError as exc:
        raise exc.within(where) from None
    rate = stream_rate.snapped(measured)
    starts = [j_t[0]]
    if "wrench" in present:
        w_t, w_i, w_report = _clean(where, session.wrench_topic, rows["wrench"], session.max_gap_s)
        notes[session.wrench_topic] = w_report
        starts.append(w_t[0])
    if "state" in present:
        s_t, s_i, s_report = _clean(where, session.state_topic, rows["state_torque"], session.max_gap_s)
        if "joint_states" in present:
            s_t, s_report["receive_latency_ms"] = _to_cycle_time(s_t, j_t)
        notes.setdefault(session.state_topic, s_report)
        starts.append(s_t[0])
    for topic, c in counts.items():
        if topic in notes:
            notes[topic]["undecodable"] = c["undecodable"]
    spans = {session.wrench_topic: w_t if "wrench" in present else None,
             session.state_topic: s_t if "state" in present else None}
    _one_clock(where, joint_source, j_t, {t: v for t, v in spans.items() if v is not None and t != joint_source},
               session.max_gap_s)
    t0 = min(starts)  # the session's clock starts with its first sample on any topic

    def raw(topic: str, t: np.ndarray, samples: Samples, index: np.ndarray, rate_hz: float, source_topic: str,
            **extra: str) -> SpooledChannel:
        spec = RAW[topic]
        attrs = {**spec.attrs(rate_hz, source_topic), **extra}
        return SpooledChannel(topic, spec.schema, tuple(spec.names), tuple(spec.units), t - t0, samples, index, attrs)

    channels = [raw(JOINT_POSITION, j_t, j_rows, j_i, rate, joint_source)]
    if "wrench" in present:
        channels.append(raw(WRENCH, w_t, rows["wrench"], w_i, stream_rate.snapped(w_report["rate_hz"]),
                            session.wrench_topic, frame=seen.get("wrench_frame") or session.link_ee_frame))
    if "state" in present:
        channels.append(raw(EXTERNAL_TORQUE, s_t, rows["state_torque"], s_i, stream_rate.snapped(s_report["rate_hz"]),
                            session.state_topic, lbr_state=branch,
                            time_axis="bag log time (ROS clock) less the median receive latency "
                                      "(LBRState's own stamps are the controller's clock)"))
    model_file = model.MODEL_2KG if session.load == "2kg" else model.MODEL_NO_LOAD
    bag_sha = ros2_bag.digest(files)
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
        "storage": stored.layout.describe(), "stack_conventions": json.dumps(_conventions(seen, rate)),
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
