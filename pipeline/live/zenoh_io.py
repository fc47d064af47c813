"""The robot's ROS 2 topics over Zenoh (rmw_zenoh), without ROS: a subscriber and a bag player.

rmw_zenoh (ROS 2 Jazzy and later) maps a topic onto the Zenoh key expression
``<domain_id>/<fully qualified topic, no leading slash>/<DDS type name>/<type hash>``, e.g.
``0/lbr/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3...``, and puts each
message as its CDR bytes (4-byte encapsulation header included) with an attachment of the
publisher's sequence number (int64 little-endian), its send time (int64 little-endian, ns since
the UNIX epoch), the GID length (one byte, 16) and the 16-byte GID (github.com/ros2/rmw_zenoh,
docs/design.md "Topic and Service name mapping to Zenoh key expressions" and "Publishers";
rmw_zenoh_cpp/src/detail/attachment_helpers.cpp). Graph discovery uses liveliness tokens under
``@ros2_lv``, a verbatim chunk that no ``*`` or ``**`` matches, so they never reach these
subscribers.

- ``KeyExpressions``: what to subscribe to: any domain, the session's topic, any type and hash
  (``*/lbr/joint_states/*/*``: exactly the two chunks rmw_zenoh appends, so a sub-topic such as
  ``/lbr/joint_states/extra`` does not match). ``publisher_key`` builds the exact key a ROS 2
  publisher uses.
- ``ZenohSource``: a Zenoh session (peer or client, multicast scouting off: it connects only
  where it is told), one subscriber per key; every sample is decoded (``Ros2Decoder``) and handed
  to ``on_sample(kind, stamp_ns, values, arrival_ns)``; one that does not decode is counted by
  topic and reason and handed to ``on_error`` (never dropped unsaid).
- ``publish_bag`` (:mod:`.zenoh_publish`): plays a ROS 2 bag's raw payloads (an MCAP file or a
  rosbag2 folder) on the exact keys, at the bag's pace, with rmw_zenoh's attachment: a stand-in
  robot for tests and demos.

Command line (:func:`pipeline.live.zenoh_publish.main`): ``python -m pipeline.live.zenoh_publish publish
BAG --listen tcp/127.0.0.1:7447 [--rate R]`` plays a bag; ``python -m pipeline.live.zenoh_publish echo
--connect tcp/127.0.0.1:7447`` prints what arrives (rates, errors, and the publish-to-callback
latency from the attachments' send times).
"""

from __future__ import annotations

import json
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.errors import PipelineError
from pipeline.robot.session import Session
from pipeline.live.ros2_messages import KINDS, ROS_TYPES, DecodeError, Ros2Decoder, dds_type_name

# Type hashes (REP-2016, RIHS01) of the standard types as rosidl generates them for Jazzy (from the
# generated C type descriptions); LBRState's depends on the driver's lbr_fri_idl branch and
# version, so the publisher uses a fixed placeholder for it. Subscribers here match any hash.
PLACEHOLDER_HASH = "RIHS01_" + "0" * 64
TYPE_HASHES = {
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "geometry_msgs/msg/WrenchStamped": "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
}

_ATTACHMENT = struct.Struct("<qqB16s")  # sequence, send time ns (UNIX), GID length (16), GID


def encode_attachment(sequence: int, source_time_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment (33 bytes)."""
    if len(gid) != 16:
        raise ValueError("a GID is 16 bytes")
    return _ATTACHMENT.pack(sequence, source_time_ns, 16, gid)


def decode_attachment(data: bytes | None) -> tuple[int, int, bytes] | None:
    """(sequence, send time ns, GID) of an rmw_zenoh attachment, None for anything else."""
    if data is None or len(data) != _ATTACHMENT.size:
        return None
    seq, t_ns, n, gid = _ATTACHMENT.unpack(data)
    return (seq, t_ns, gid) if n == 16 else None


def _topic_chunks(topic: str) -> str:
    name = topic.strip("/")
    if not name or "//" in name or any(c in name for c in "*$?#"):
        raise PipelineError(f"topic {topic!r}: not a valid ROS 2 topic name for a Zenoh key expression")
    return name


def subscription_key(topic: str, domain: int | None = None) -> str:
    """``*/lbr/joint_states/*/*``: the topic in one domain (any domain if None), any type and hash."""
    return f"{'*' if domain is None else int(domain)}/{_topic_chunks(topic)}/*/*"


def publisher_key(topic: str, ros_type: str, domain: int = 0, type_hash: str | None = None) -> str:
    """The exact key an rmw_zenoh publisher puts on, e.g.
    ``0/lbr/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``; the type hash is the
    Jazzy one for the standard types, ``PLACEHOLDER_HASH`` for others unless given."""
    h = type_hash or TYPE_HASHES.get(ros_type, PLACEHOLDER_HASH)
    return f"{int(domain)}/{_topic_chunks(topic)}/{dds_type_name(ros_type)}/{h}"


_DEFAULT_SESSION = Session()


@dataclass(frozen=True)
class KeyExpressions:
    """The three key expressions to subscribe to, by kind."""

    joint_states: str = subscription_key(_DEFAULT_SESSION.joint_states_topic)
    wrench: str = subscription_key(_DEFAULT_SESSION.wrench_topic)
    state: str = subscription_key(_DEFAULT_SESSION.state_topic)

    @classmethod
    def from_session(cls, session: Session, domain: int | None = None) -> "KeyExpressions":
        return cls(subscription_key(session.joint_states_topic, domain), subscription_key(session.wrench_topic, domain),
                   subscription_key(session.state_topic, domain))

    def items(self) -> tuple[tuple[str, str], ...]:
        return (("joint_states", self.joint_states), ("wrench", self.wrench), ("state", self.state))


def publisher_keys(session: Session | None = None, domain: int = 0) -> dict[str, str]:
    """Topic -> exact publisher key for the session's three topics."""
    session = session or Session()
    return {session.joint_states_topic: publisher_key(session.joint_states_topic, ROS_TYPES["joint_states"], domain),
            session.wrench_topic: publisher_key(session.wrench_topic, ROS_TYPES["wrench"], domain),
            session.state_topic: publisher_key(session.state_topic, ROS_TYPES["state"], domain)}


def zenoh_config(mode: str = "peer", connect: Iterable[str] = (), listen: Iterable[str] = ()):
    """A Zenoh configuration that goes only where it is told: multicast scouting off, the given
    endpoints (e.g. ``tcp/127.0.0.1:7447``) to connect to and listen on, nothing else (a peer
    listens on no port unless told to)."""
    import zenoh

    if mode not in ("peer", "client"):
        raise PipelineError(f"zenoh mode {mode!r}: expected peer or client")
    connect, listen = [str(e) for e in connect], [str(e) for e in listen]
    for e in connect + listen:
        if not re.fullmatch(r"[a-z0-9]+/\S+", e):
            raise PipelineError(f"zenoh endpoint {e!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if mode == "client" and listen:
        raise PipelineError("zenoh: a client does not listen (use mode peer, or connect only)")
    if mode == "client" and not connect:
        raise PipelineError("zenoh: a client needs an endpoint to connect to (e.g. tcp/127.0.0.1:7447)")
    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    except Exception as exc:  # zenoh.ZError on a malformed endpoint
        raise PipelineError(f"zenoh configuration (connect {connect}, listen {listen}): {_zenoh_error(exc)}") from None
    return conf


def _zenoh_error(exc: BaseException) -> str:
    """A ZError's text on one line, without the Rust source location it ends with."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", " ".join(str(exc).split()))


def open_session(mode: str, connect: Iterable[str], listen: Iterable[str]) -> Any:
    """A Zenoh session of :func:`zenoh_config`'s (a one-line error when it cannot open)."""
    import zenoh

    conf = zenoh_config(mode, connect, listen)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError: an endpoint that cannot be bound or reached
        raise PipelineError(f"zenoh: cannot open a {mode} session (connect {list(connect)}, listen {list(listen)}): "
                            f"{_zenoh_error(exc)}") from None


OnSample = Callable[[str, "int | None", np.ndarray, int], None]
# on_error(topic, reason, message, arrival_ns): a sample that did not decode (reason: REASONS).
OnError = Callable[[str, str, str, int], None]


class ZenohSource:
    """Subscribes to the robot's three topics and hands each decoded sample to ``on_sample``.

    ``on_sample(kind, stamp_ns, values, arrival_ns)`` runs on the subscriber's thread (zenoh-python
    gives each subscriber its own), never two at once (a lock serialises the three);
    ``arrival_ns`` is ``time.monotonic_ns()`` at the callback's entry. Samples of one topic arrive
    in the order published; across topics they may not (measured: a burst interleaves the
    three threads out of publication order). A sample that does not decode is counted in
    ``decode_errors`` by (topic, reason) and handed to ``on_error(topic, reason, message,
    arrival_ns)`` if given; it and an exception from ``on_sample`` are counted in ``errors``
    (``first_error`` keeps the first message), and the subscriber goes on.

    Counters: ``received`` (decoded samples by kind), ``missed`` (gaps in the publishers'
    attachment sequence numbers, by kind: samples lost on the way), and with
    ``record_transit=True`` ``transit_ns`` (by kind, wall-clock callback entry minus the
    attachment's send time: the publish-to-callback latency when both ends share a clock).
    """

    def __init__(self, keys: KeyExpressions | None = None, *, connect: Iterable[str] = (), listen: Iterable[str] = (),
                 mode: str = "peer", decoder: Ros2Decoder | None = None, session: Session | None = None,
                 check_type: bool = True, record_transit: bool = False):
        session = session or Session()
        self.keys = keys or KeyExpressions.from_session(session)
        self.connect, self.listen, self.mode = tuple(connect), tuple(listen), mode
        zenoh_config(mode, self.connect, self.listen)  # options checked before anything opens
        self.decoder = decoder or Ros2Decoder(session)
        self.check_type = check_type
        self.record_transit = record_transit
        self.errors = 0
        self.first_error: str | None = None
        self.decode_errors: dict[tuple[str, str], int] = {}  # (topic, reason) -> samples not decoded
        self.received = dict.fromkeys(KINDS, 0)
        self.missed = dict.fromkeys(KINDS, 0)
        self.transit_ns: dict[str, list[int]] = {k: [] for k in KINDS}
        self._last_seq: dict[tuple[str, bytes], int] = {}
        self._lock = threading.RLock()  # re-entrant: on_sample may call close()
        self._zsession: Any = None  # a zenoh.Session once started
        self._subscribers: list = []
        self._closed = False

    # -- life cycle -------------------------------------------------------------------------------

    def start(self, on_sample: OnSample, on_error: OnError | None = None) -> "ZenohSource":
        if self._zsession is not None:
            raise PipelineError("zenoh source: already started")
        if self._closed:
            raise PipelineError("zenoh source: closed")
        self._zsession = open_session(self.mode, self.connect, self.listen)
        try:
            for kind, key in self.keys.items():
                self._subscribers.append(self._zsession.declare_subscriber(key, self._callback(kind, on_sample,
                                                                                               on_error)))
        except Exception as exc:
            self.close()
            raise PipelineError(f"zenoh: cannot subscribe to {key!r}: {_zenoh_error(exc)}") from None
        return self

    def close(self) -> None:
        with self._lock:
            self._closed = True
        subscribers, self._subscribers = self._subscribers, []
        for sub in subscribers:
            try:
                sub.undeclare()
            except Exception:
                pass
        zs, self._zsession = self._zsession, None
        if zs is not None:
            try:
                zs.close()
            except Exception:
                pass

    def __enter__(self) -> "ZenohSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def zenoh_session(self) -> Any:
        """The Zenoh session once started (None before): live mode's commands go out on it."""
        return self._zsession

    @property
    def peers(self) -> int:
        """How many Zenoh peers and routers the session is connected to now."""
        if self._zsession is None:
            return 0
        info = self._zsession.info
        return len(info.peers_zid()) + len(info.routers_zid())

    # -- the subscriber callback -------------------------------------------------------------------

    def _error(self, text: str) -> None:
        self.errors += 1
        if self.first_error is None:
            self.first_error = text

    def _decode_error(self, topic: str, reason: str, text: str, arrival: int, on_error: OnError | None) -> None:
        self._error(text)
        key = (topic, reason)
        self.decode_errors[key] = self.decode_errors.get(key, 0) + 1
        if on_error is not None:
            try:
                on_error(topic, reason, text, arrival)
            except Exception as exc:
                self._error(f"on_error ({topic}): {type(exc).__name__}: {exc}")

    def _callback(self, kind: str, on_sample: OnSample, on_error: OnError | None = None):
        decode = self.decoder.decoder(kind)
        topic = self.decoder.topics[kind]
        want_type = dds_type_name(ROS_TYPES[kind])
        lock, received, missed, last_seq, transit = self._lock, self.received, self.missed, self._last_seq, self.transit_ns
        monotonic_ns, time_ns = time.monotonic_ns, time.time_ns

        def on_zenoh_sample(sample) -> None:
            arrival = monotonic_ns()
            wall = time_ns() if self.record_transit else 0
            with lock:
                if self._closed:
                    return
                try:
                    if self.check_type:
                        chunks = str(sample.key_expr).split("/")
                        if len(chunks) < 3 or chunks[-2] != want_type:
                            raise DecodeError(topic, "type", f"key {sample.key_expr} carries another type than "
                                                             f"{want_type}")
                    stamp, values = decode(sample.payload.to_bytes())
                except DecodeError as exc:
                    self._decode_error(topic, exc.reason, str(exc), arrival, on_error)
                    return
                except Exception as exc:  # nothing may escape into Zenoh's thread
                    self._decode_error(topic, "other", f"topic {topic}: {type(exc).__name__}: {exc}", arrival, on_error)
                    return
                att = sample.attachment
                if att is not None:
                    meta = decode_attachment(att.to_bytes())
                    if meta is not None:
                        seq, sent, gid = meta
                        prev = last_seq.get((kind, gid))
                        if prev is not None and seq > prev + 1:
                            missed[kind] += seq - prev - 1
                        last_seq[(kind, gid)] = seq
                        if wall:
                            transit[kind].append(wall - sent)
                received[kind] += 1
                try:
                    on_sample(kind, stamp, values, arrival)
                except Exception as exc:
                    self._error(f"on_sample ({kind}): {type(exc).__name__}: {exc}")

        return on_zenoh_sample
