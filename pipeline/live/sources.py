"""Where live frames come from: ``replay:FILE`` (a recording or a ROS 2 session bag, at its own
pace) or ``zenoh:`` (the robot's ROS 2 topics over rmw_zenoh).

A source calls ``on_sample(kind, stamp_ns, values, arrival_ns)`` from its own thread for every
sample, kind one of ``joint_states`` (7 joint angles, rad), ``wrench`` (force and torque on the
robot at the flange, flange coordinates) and ``state`` (LBRState: 7 measured joint angles, then
7 external torques); ``arrival_ns`` is ``time.monotonic_ns()`` when the sample reached us.

A source's ``clock`` is what its stamps count from (:class:`pipeline.recording.clock.Clock`: a
replay's from its recording's epoch, a robot's are ROS time). Its ``rate_hz`` is its frame rate
from its own stamps (:func:`pipeline.robot.rate.recognise`): a replay's at once, from all of
them; a robot's None until the frame loop has seen its first joint_states stamps
(``describe(rate_hz)`` then completes the raw channels' description).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline import catalogue
from pipeline.models import data, model, model_input
from pipeline.errors import OptionError, PipelineError
from pipeline.recording import MAGIC, PROFILE, Recording, own_attrs
from pipeline.recording.clock import ROS_TIME, Clock, of_source
from pipeline.robot.channels import RAW
from pipeline.robot.session import Session

from pipeline.robot import rate as stream_rate

JOINT_POSITION, WRENCH, EXTERNAL_TORQUE = (s.topic for s in catalogue.ROBOT_RAW)

# What an ingest says about its bag, not true of a live stream of it.
_INGEST_ONLY = ("notes", "topic_report", "ignored_topics")
# At one stamp the force samples go first, so that a frame meets its own wrench.
_ORDER = {"wrench": 0, "state": 1, "joint_states": 2}


class ReplaySource:
    """A finished session played as if it were live: samples at their recorded times, scaled by
    ``1 / rate``; ``duration`` (s of session time) cuts it short."""

    kind = "replay"

    def __init__(self, path: Path, session: Session | None = None, rate: float = 1.0, duration: float | None = None,
                 configured_rate_hz: float = 0.0):
        if rate <= 0:
            raise OptionError("--rate", "must be positive", rate)
        self.path, self.rate, self.duration = Path(path), rate, duration
        if not self.path.exists():
            raise PipelineError(f"option --source replay:{path}: no such file")
        channels, self.meta = _read(self.path, session)
        # What the replayed session times count from (the bag's first stamp, on the ROS clock).
        self.clock = of_source(self.meta, str(self.path))
        joints = channels.get(JOINT_POSITION)
        if joints is None:
            raise PipelineError(f"option --source replay:{path}: no robot joint angles ({JOINT_POSITION}); "
                                f"live mode replays robot sessions")
        replayed = _replayed_session(self.path, self.meta)
        topic = joints.attrs.get("source_topic", JOINT_POSITION)
        try:
            self.rate_hz = stream_rate.recognise(joints.log_time_ns, topic, (("the session's rate_hz", replayed.rate_hz),
                                                                             ("live.rate_hz", configured_rate_hz)))
        except PipelineError as exc:
            raise exc.within(self.path) from None
        _one_clock(self.path, joints, channels)
        # As the recording or bag describes them (rates, source topics), to be recorded so again.
        self.raw_attrs = {t: own_attrs(channels[t].attrs) for t in RAW if t in channels}
        samples = []
        # Cut at the duration after the first sample of any channel: then no stamp, however far
        # from the others, makes the replay wait longer than it was asked to last.
        first_ns = min(int(c.log_time_ns[0]) for c in channels.values() if len(c))
        end_ns = None if duration is None else int(round(duration * 1e9)) + first_ns
        for topic, kind in ((JOINT_POSITION, "joint_states"), (WRENCH, "wrench"), (EXTERNAL_TORQUE, "state")):
            ch = channels.get(topic)
            if ch is None:
                continue
            values = ch.values
            if kind == "state":  # an LBRState carries the joint angles too
                q = np.column_stack([np.interp(ch.time, joints.time, joints.values[:, k]) for k in range(7)])
                values = np.hstack([q, ch.values])
            for t, v in zip(ch.log_time_ns.tolist(), values):
                if end_ns is None or t < end_ns:
                    samples.append((t, _ORDER[kind], kind, v))
        samples.sort(key=lambda s: (s[0], s[1]))
        self.samples = samples
        self.finished = threading.Event()
        self._next = 0
        self._start_ns: int | None = None
        self.sent = 0

    @property
    def span_s(self) -> float:
        return (self.samples[-1][0] - self.samples[0][0]) / 1e9 if self.samples else 0.0

    # A replay is pulled by the frame loop rather than pushed from a thread of its own: a
    # second Python thread would wait for the interpreter lock (held through every OpenSim
    # call) for each sample, which showed as milliseconds of latency.

    def start(self, on_sample=None) -> None:
        self._start_ns = time.monotonic_ns() + 20_000_000  # a moment for the loop to be waiting
        if not self.samples:
            self.finished.set()

    def _due(self, i: int) -> int:
        start = self._start_ns
        assert start is not None, "a replay is pulled once started"
        return start + int((self.samples[i][0] - self.samples[0][0]) / self.rate)

    def next_due_ns(self) -> int | None:
        """When the next sample arrives (monotonic ns), or None when all have."""
        return self._due(self._next) if self._next < len(self.samples) else None

    def pull(self, now_ns: int) -> list:
        """The samples that have arrived by ``now_ns``, as (kind, stamp, values, arrival): the
        arrival is when the robot would have delivered each, so lateness counts as latency."""
        out = []
        while self._next < len(self.samples):
            due = self._due(self._next)
            if due > now_ns:
                break
            t, _, kind, values = self.samples[self._next]
            out.append((kind, t, values, due))
            self._next += 1
        self.sent += len(out)
        if self._next >= len(self.samples):
            self.finished.set()
        return out

    def close(self) -> None:
        self._next = len(self.samples)
        self.finished.set()


class ZenohLiveSource:
    """The robot's topics over Zenoh (rmw_zenoh key expressions, CDR payloads)."""

    kind = "zenoh"

    def __init__(self, spec: str, session: Session, trial: str):
        from pipeline.live.zenoh_io import KeyExpressions, ZenohSource

        options = zenoh_options(spec)
        keys = KeyExpressions.from_session(session)
        overrides = {k: options.pop(k) for k in ("joint_states", "wrench", "state") if k in options}
        if overrides:
            keys = KeyExpressions(**{**asdict(keys), **overrides})
        connect = [v for v in options.pop("connect", "").split(",") if v]
        listen = [v for v in options.pop("listen", "").split(",") if v]
        mode = options.pop("mode", "peer")
        if options:
            raise PipelineError(f"option --source {spec}: unknown setting {sorted(options)[0]!r} "
                                f"(connect, listen, mode, joint_states, wrench, state)")
        self.source = ZenohSource(keys, connect=connect, listen=listen, mode=mode, session=session)
        self.session = session
        self.clock = Clock(0, ROS_TIME)  # the messages' header stamps: ROS time itself
        self.rate_hz: float | None = None  # from the stream's stamps (describe)
        self.describe(None)
        self.finished = threading.Event()  # never: a robot streams until stopped
        self.meta = session_meta(session, trial, f"live over Zenoh ({spec})")
        self.span_s = 0.0

    def describe(self, rate_hz: float | None) -> None:
        """The raw channels' attributes, with the joint angles' rate once the stamps told it.
        The wrench's and the state's rates are the driver's business: not known before they
        arrive, so not claimed."""
        self.rate_hz = rate_hz
        s = self.session
        self.raw_attrs = {JOINT_POSITION: RAW[JOINT_POSITION].attrs(rate_hz, s.joint_states_topic),
                          WRENCH: RAW[WRENCH].attrs(None, s.wrench_topic),
                          EXTERNAL_TORQUE: RAW[EXTERNAL_TORQUE].attrs(None, s.state_topic)}

    @property
    def decode_errors(self) -> dict[tuple[str, str], int]:
        return self.source.decode_errors

    def start(self, on_sample, on_error=None) -> None:
        self.source.start(on_sample, on_error)

    @property
    def zenoh_session(self):
        return self.source.zenoh_session

    def close(self) -> None:
        self.source.close()


def zenoh_options(spec: str, option: str = "--source") -> dict[str, str]:
    """``zenoh:`` or ``zenoh:connect=tcp/127.0.0.1:7447;joint_states=*/lbr/joint_states/**``."""
    body = spec[len("zenoh:"):]
    out = {}
    for part in filter(None, body.split(";")):
        if "=" not in part:
            raise OptionError(option, f"expected KEY=VALUE settings separated by ';', got {part!r}", spec)
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def session_meta(session: Session, trial: str, source: str) -> dict[str, str]:
    """The recording metadata of a live session (as ``ingest ros2`` writes for a bag)."""
    model_file = model.MODEL_2KG if session.load == "2kg" else model.MODEL_NO_LOAD
    return {"dataset": "robot", "trial": trial, "task": "live robot session", "load": session.load,
            "model_file": model_file, "model_sha256": model.sha256_file(data.path(model_file)),
            "session": json.dumps(asdict(session)), "source": source}


def _replayed_session(path: Path, meta: dict[str, str]) -> Session:
    """The session the replayed recording (or bag) was made with (its metadata ``session``)."""
    if "session" not in meta:
        return Session()
    return Session.from_metadata(meta, path)


def _one_clock(path: Path, joints, channels: dict) -> None:
    """Refuse a replay whose channels do not overlap the joint angles in time (one's clock is not
    the others'): it would wait out the difference between them, however long."""
    lo, hi = int(joints.log_time_ns[0]), int(joints.log_time_ns[-1])
    for topic, ch in channels.items():
        if len(ch) and (int(ch.log_time_ns[-1]) < lo or int(ch.log_time_ns[0]) > hi):
            raise PipelineError(f"{path}: channel {topic} spans {ch.log_time_ns[0] / 1e9:.3f} .. "
                                f"{ch.log_time_ns[-1] / 1e9:.3f} s and {JOINT_POSITION} {lo / 1e9:.3f} .. {hi / 1e9:.3f} s: "
                                f"they do not overlap (not one session's clock)")


def _read(path: Path, session: Session | None):
    """Raw channels and metadata of a recording (our MCAP profile) or a ROS 2 bag (an MCAP file
    or a rosbag2 folder)."""
    head = b""
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(64)
    from pipeline.sources import bag_storage

    if path.is_file() and not head.startswith(MAGIC) and bag_storage.sniff(path) not in ("sqlite3", "zstd"):
        raise PipelineError(f"option --source replay:{path}: {bag_storage.sniff(path)}, not a recording or a ROS 2 bag")
    if head.startswith(MAGIC) and PROFILE.encode() in head:
        rec = Recording.open(path)
        rec.verify()  # every chunk, read or not: a damaged file is not replayed as if whole
        model_input.materialise(rec)  # a model it keeps, where the stages find it (as `pipeline run` does)
        channels = {t: rec.read(t) for t in RAW if t in rec}
        meta = {k: v for k, v in rec.recording_metadata.items() if k not in _INGEST_ONLY}
        if session is not None:
            meta["session"] = json.dumps(asdict(session))
        meta["source"] = f"replay of {path.name}"
        return channels, meta
    from pipeline.sources import ros2

    bag_channels, bag_meta, _ = ros2.read_session(path, session)
    meta = {k: v for k, v in bag_meta["recording"].items() if k not in _INGEST_ONLY}
    meta["source"] = f"replay of {path.name}"
    return {c.topic: c for c in bag_channels}, meta


def open_source(spec: str, session: Session | None, rate: float, duration: float | None, rate_hz: float, trial: str):
    """``rate_hz``: the configured frame rate (live.rate_hz; 0: none), a check of the stamps'."""
    if spec.startswith("replay:"):
        return ReplaySource(Path(spec[len("replay:"):]), session, rate, duration, rate_hz)
    if spec.startswith("zenoh:"):
        return ZenohLiveSource(spec, session or Session(), trial)
    raise OptionError("--source", "expected replay:FILE or zenoh:[SETTINGS]", spec)
