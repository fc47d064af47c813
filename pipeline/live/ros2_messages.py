"""The robot's three ROS 2 messages decoded from raw CDR bytes, without ROS.

A payload is what rmw_zenoh puts on the wire and what a ROS 2 MCAP bag stores for message
encoding ``cdr``: the 4-byte encapsulation header (``00 01 00 00``, little-endian plain CDR)
followed by the message. Each type is decoded by mcap-ros2-support's dynamic decoder
(``mcap_ros2._dynamic.generate_dynamic``, a private module: the dependency pin keeps it), built once
per type from a message definition: by default the stack's own (:mod:`pipeline.robot.messages`:
the lbr_fri_idl and sensor_msgs/geometry_msgs texts, as a bag stores them), or any other
definition passed in (the definitions a bag stores: ``definitions_from_bag``).

``Ros2Decoder.decode(kind, payload) -> (stamp_ns, values)``, kind one of ``KINDS``:

- ``joint_states`` (sensor_msgs/msg/JointState): header stamp, the 7 positions in ``lbr.JOINTS``
  order (names ``<robot_name>_A1`` .. as rolling has them, bare ``A1`` .. as the releases do, or
  the session's ``joints``);
- ``wrench`` (geometry_msgs/msg/WrenchStamped, frame ``<robot_name>_link_ee`` (rolling),
  ``<robot_name>/link_ee`` (the releases), the session's ``wrench_frame``, or empty): header
  stamp, (force x, y, z, torque x, y, z);
- ``state`` (lbr_fri_idl/msg/LBRState): no stamp (the message has no header, and its own
  time_stamp is the KUKA controller's clock; a caller uses the arrival time), 14 values:
  measured_joint_position then external_torque.

LBRState has only fixed-size fields, so a payload's length says which lbr_fri_idl branch wrote
it (372 bytes fri-1, 316 fri-2: :func:`pipeline.robot.messages.lbr_state_variant`). With the
session's ``lbr_state = "auto"`` both branches' decoders are built and each payload goes to the
one its size names; ``fri-1`` or ``fri-2`` accepts that branch only. A payload of another length
is an error naming both sizes, never silently shifted numbers.

Everything a payload can get wrong raises :class:`DecodeError` (a ``PipelineError`` naming the
topic) with a ``reason``, one of ``REASONS``: what a live source counts and records per topic.

Measured on this machine (2 cores, Python 3.11, ``python -m pipeline.live.ros2_messages``, best
of 5 x 20000): decode of a JointState (7 joints, positions and efforts) 16 us per message
(22 us with other work on both cores), WrenchStamped 9 us, LBRState 15 us, numpy array included.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError
from pipeline.robot import messages
from pipeline.kernels.lbr import JOINTS
from pipeline.robot.session import Session

KINDS = ("joint_states", "wrench", "state")
ROS_TYPES = {"joint_states": messages.JOINT_STATE, "wrench": messages.WRENCH_STAMPED, "state": messages.LBR_STATE}
DEFINITIONS = {kind: messages.definition(t) for kind, t in ROS_TYPES.items()}  # LBRState: fri-1
N_VALUES = {"joint_states": len(JOINTS), "wrench": 6, "state": 2 * len(JOINTS)}
VALUE_NAMES = {"joint_states": tuple(f"position {j}" for j in JOINTS),
               "wrench": ("force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z"),
               "state": (*(f"measured_joint_position {j}" for j in JOINTS), *(f"external_torque {j}" for j in JOINTS))}
# Why a payload was not decoded (the index is what /live/decode_errors records).
REASONS = ("not_cdr", "size", "malformed", "type", "content", "other")


class DecodeError(PipelineError):
    """A payload that does not decode: ``topic`` and ``reason`` (one of ``REASONS``) for the
    counts, the message for people."""

    def __init__(self, topic: str, reason: str, message: str):
        super().__init__(f"topic {topic}: {message}")
        self.topic, self.reason = topic, reason


_PRIMITIVE_SIZES = {"bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4,
                    "uint32": 4, "int64": 8, "uint64": 8, "float32": 4, "float64": 8}


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``: the type as
    rmw_zenoh names it in key expressions (the DDS name of the CDR type)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise PipelineError(f"ROS type {ros_type!r}: expected package/msg/Name")
    return f"{parts[0]}::{parts[1]}::dds_::{parts[2]}_"


def _top_level_text(definition: str) -> str:
    return re.split(r"^={3,}\s*$", definition, maxsplit=1, flags=re.MULTILINE)[0]


def _fixed_size(ros_type: str, definition: str) -> int | None:
    """The payload size (header included) of a message whose fields are all fixed-size numbers,
    else None. CDR aligns each primitive to its size, counted from the end of the header."""
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    pkg, name = ros_type.split("/")[0], ros_type.split("/")[-1]
    text = "\n".join(line for line in _top_level_text(definition).splitlines() if line.strip())
    spec = parse_message_string(pkg, name, text)
    offset = 0
    for f in spec.fields:
        t = f.type
        size = _PRIMITIVE_SIZES.get(t.type) if t.is_primitive_type() else None
        if size is None or (t.is_array and not t.is_fixed_size_array()):
            return None
        count = t.array_size if t.is_array else 1
        if count is None:
            return None
        offset += -offset % size
        offset += size * count
    return 4 + offset


def definitions_from_bag(bag: str | Path, session: Session | None = None) -> dict[str, str]:
    """The message definitions a ROS 2 bag (an MCAP file or a rosbag2 folder) stores for the
    session's three topics (only those present), keyed by kind: to decode live payloads of the
    same driver as that bag."""
    from pipeline.sources import bag_storage

    session = session or Session()
    wanted = {session.joint_states_topic: "joint_states", session.wrench_topic: "wrench", session.state_topic: "state"}
    out: dict[str, str] = {}
    with bag_storage.Bag(Path(bag)) as stored:
        for topic, ros_type in stored.topics.items():
            kind = wanted.get(topic)
            if kind is None:
                continue
            if ros_type != ROS_TYPES[kind]:
                raise PipelineError(f"{bag}: topic {topic} has schema {ros_type}, expected {ROS_TYPES[kind]} "
                                    f"(the session's {kind}_topic)")
            if stored.definitions.get(topic):  # a bag that stores none: the stack's own serve
                out[kind] = stored.definitions[topic]
    return out


class Ros2Decoder:
    """Decoders of the three message types, each built once; ``decode`` is thread-safe (no state
    but a small cache of joint-name orders).

    ``definitions``: texts by kind that replace the stack's (a bag's own, for instance); a given
    LBRState definition is then the only one, its size checked as a branch's would be."""

    def __init__(self, session: Session | None = None, definitions: Mapping[str, str] | None = None):
        from mcap_ros2._dynamic import generate_dynamic

        session = session or Session()
        self.session = session
        self.topics = {"joint_states": session.joint_states_topic, "wrench": session.wrench_topic,
                       "state": session.state_topic}
        defs = dict(DEFINITIONS)
        for kind, text in (definitions or {}).items():
            if kind not in KINDS:
                raise PipelineError(f"message definitions: unknown kind {kind!r} (one of {', '.join(KINDS)})")
            defs[kind] = text
        # LBRState: the branches that may arrive, by name.
        if definitions and "state" in definitions:
            self.state_definitions = {"given": defs["state"]}
        elif session.lbr_state == "auto":
            self.state_definitions = dict(messages.LBR_STATE_DEFINITIONS)
        else:
            self.state_definitions = {session.lbr_state: messages.LBR_STATE_DEFINITIONS[session.lbr_state]}
        defs["state"] = next(iter(self.state_definitions.values()))
        self.definitions = defs

        def build(kind: str, text: str) -> Callable:
            ros_type = ROS_TYPES[kind]
            try:
                return generate_dynamic(ros_type, text)[ros_type]
            except Exception as exc:  # the vendored rosidl parser raises assorted types
                raise PipelineError(f"topic {self.topics[kind]}: the {ros_type} definition does not parse "
                                    f"({type(exc).__name__}: {exc})") from None

        self._raw: dict[str, Callable] = {kind: build(kind, defs[kind]) for kind in ("joint_states", "wrench")}
        # Payload length -> (branch, its decoder). A serializer may pad the end by 4 bytes.
        self._state_by_size: dict[int, tuple[str, Callable]] = {}
        self.state_sizes: dict[str, int | None] = {}
        self._state_any: tuple[str, Callable] | None = None
        for branch, text in self.state_definitions.items():
            fn = build("state", text)
            size = _fixed_size(ROS_TYPES["state"], text)
            self.state_sizes[branch] = size
            if size is None:  # a definition with variable-size fields: no length to check
                self._state_any = (branch, fn)
            else:
                for n in (size, size + 4):
                    self._state_by_size.setdefault(n, (branch, fn))
        self.joint_names = session.joint_names
        self.wrench_frames = session.wrench_frames
        self._orders: dict[tuple[str, ...], list[int]] = {}
        self._decoders = {"joint_states": self._joint_states, "wrench": self._wrench, "state": self._state}

    def decoder(self, kind: str) -> Callable[[bytes], tuple[int | None, np.ndarray]]:
        """The decode function of one kind: ``payload -> (stamp_ns, values)``."""
        try:
            return self._decoders[kind]
        except KeyError:
            raise PipelineError(f"unknown message kind {kind!r} (one of {', '.join(KINDS)})") from None

    def decode(self, kind: str, payload: bytes) -> tuple[int | None, np.ndarray]:
        return self.decoder(kind)(payload)

    def message(self, kind: str, payload: bytes):
        """The whole decoded message (a namespace of its fields), for inspection."""
        self.decoder(kind)
        if kind == "state":
            return self._parse("state", payload, self._state_decoder(payload)[1])
        return self._parse(kind, payload)

    def state_branch(self, payload: bytes) -> str:
        """Which LBRState branch decodes this payload (``fri-1``, ``fri-2``; ``given`` for a
        definition passed in); DecodeError if none."""
        return self._state_decoder(payload)[0]

    # -- per kind ---------------------------------------------------------------------------------

    def _parse(self, kind: str, payload: bytes, fn: Callable | None = None):
        topic = self.topics[kind]
        if len(payload) < 4 or payload[1] not in (0, 1):
            raise DecodeError(topic, "not_cdr", f"not a plain CDR payload ({len(payload)} bytes, "
                                                f"header {bytes(payload[:4]).hex() or 'none'})")
        try:
            return (fn or self._raw[kind])(payload)
        except Exception as exc:  # struct.error, IndexError, UnicodeDecodeError, ValueError, ...
            raise DecodeError(topic, "malformed", f"cannot decode {len(payload)} bytes as {ROS_TYPES[kind]} "
                                                  f"({type(exc).__name__}: {exc})") from None

    def _joint_states(self, payload: bytes) -> tuple[int, np.ndarray]:
        m = self._parse("joint_states", payload)
        names = tuple(m.name)
        order = self._orders.get(names)
        if order is None:
            order = self._order(names, len(m.position))
        position = m.position
        stamp = m.header.stamp
        values = np.array([position[k] for k in order], dtype=float)
        return stamp.sec * 1_000_000_000 + stamp.nanosec, self._finite("joint_states", values)

    def _order(self, names: tuple[str, ...], n_positions: int) -> list[int]:
        topic = self.topics["joint_states"]
        index = {n: i for i, n in enumerate(names)}
        wanted = next((s for s in self.session.joint_name_sets if all(n in index for n in s)), None)
        if wanted is None:
            first = self.session.joint_name_sets[0]
            k = next(i for i, n in enumerate(first) if n not in index)
            missing = first[k] if self.session.joints else f"{first[k]} ({JOINTS[k]})"
            raise DecodeError(topic, "content", f"joint {missing} is missing (names: {', '.join(names) or 'none'}; "
                                                f"the session's robot_name is {self.session.robot_name!r})")
        order = [index[n] for n in wanted]
        if max(order) >= n_positions:
            raise DecodeError(topic, "content", f"{len(names)} joint names but {n_positions} positions")
        if len(self._orders) < 64:
            self._orders[names] = order
        return order

    def _wrench(self, payload: bytes) -> tuple[int, np.ndarray]:
        m = self._parse("wrench", payload)
        frame = m.header.frame_id
        if frame not in self.wrench_frames:
            raise DecodeError(self.topics["wrench"], "content",
                              f"in frame {frame!r}, expected {' or '.join(self.wrench_frames[:-1])} (the flange)")
        f, t = m.wrench.force, m.wrench.torque
        stamp = m.header.stamp
        values = np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=float)
        return stamp.sec * 1_000_000_000 + stamp.nanosec, self._finite("wrench", values)

    def _state_decoder(self, payload: bytes) -> tuple[str, Callable]:
        got = self._state_by_size.get(len(payload))
        if got is not None:
            return got
        if self._state_any is not None:
            return self._state_any
        topic, n = self.topics["state"], len(payload)
        branches = ", ".join(f"{b} {s}" for b, s in messages.LBR_STATE_SIZES.items())
        if "given" in self.state_definitions:
            text = (f"a {n}-byte LBRState, but the definition in use gives {self.state_sizes['given']} bytes "
                    f"(lbr_fri_idl branches: {branches} bytes)")
        elif len(self.state_definitions) > 1:
            text = f"a {n}-byte LBRState, of neither lbr_fri_idl branch ({branches} bytes)"
        else:
            (branch, size), = self.state_sizes.items()
            text = (f"a {n}-byte LBRState, but the session's lbr_state {branch} gives {size} bytes ({branches} bytes; "
                    f"lbr_state auto takes either)")
        raise DecodeError(topic, "size", text)

    def _state(self, payload: bytes) -> tuple[None, np.ndarray]:
        m = self._parse("state", payload, self._state_decoder(payload)[1])
        q, tau = m.measured_joint_position, m.external_torque
        if len(q) != len(JOINTS) or len(tau) != len(JOINTS):
            raise DecodeError(self.topics["state"], "content", f"{len(q)} joint positions and {len(tau)} external "
                                                               f"torques, expected {len(JOINTS)}")
        return None, self._finite("state", np.array([*q, *tau], dtype=float))

    def _finite(self, kind: str, values: np.ndarray) -> np.ndarray:
        """``values``, unless one is NaN or infinite: a joint angle, force or torque is never
        missing (the raw channels' schemas allow no null), so such a payload is refused."""
        if np.isfinite(values).all():
            return values
        k = int(np.flatnonzero(~np.isfinite(values))[0])
        raise DecodeError(self.topics[kind], "content", f"value {VALUE_NAMES[kind][k]} is {values[k]} (not a finite number)")


class Ros2Encoder:
    """CDR payloads (with their header) from message dicts, by the same definitions (LBRState of
    branch ``fri``): for test publishers and for tests of the decoder. Fields left out take
    their zero/default value."""

    def __init__(self, definitions: Mapping[str, str] | None = None, fri: str = "fri-1",
                 session: Session | None = None):
        from mcap_ros2._dynamic import serialize_dynamic

        self.session = session or Session()
        defs = {**DEFINITIONS, "state": messages.LBR_STATE_DEFINITIONS[fri], **(definitions or {})}
        self._encode = {kind: serialize_dynamic(ROS_TYPES[kind], defs[kind])[ROS_TYPES[kind]] for kind in KINDS}

    def encode(self, kind: str, message: Mapping) -> bytes:
        return self._encode[kind](message)

    def joint_state(self, stamp_ns: int, positions, names=None, velocity=(), effort=()) -> bytes:
        names = list(names) if names is not None else list(self.session.joint_names)
        return self.encode("joint_states", {"header": {"stamp": _stamp(stamp_ns), "frame_id": ""}, "name": names,
                                            "position": [float(v) for v in positions],
                                            "velocity": [float(v) for v in velocity], "effort": [float(v) for v in effort]})

    def wrench(self, stamp_ns: int, values, frame_id: str | None = None) -> bytes:
        v = [float(x) for x in values]
        frame_id = self.session.link_ee_frame if frame_id is None else frame_id
        return self.encode("wrench", {"header": {"stamp": _stamp(stamp_ns), "frame_id": frame_id},
                                      "wrench": {"force": dict(zip("xyz", v[:3])), "torque": dict(zip("xyz", v[3:]))}})

    def state(self, measured_joint_position, external_torque, **fields) -> bytes:
        return self.encode("state", {"measured_joint_position": [float(x) for x in measured_joint_position],
                                     "external_torque": [float(x) for x in external_torque], **fields})


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


_DEFAULT: Ros2Decoder | None = None


def decoder(kind: str) -> Callable[[bytes], tuple[int | None, np.ndarray]]:
    """The decode function of one kind with the default definitions and session topics."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Ros2Decoder()
    return _DEFAULT.decoder(kind)


def _benchmark(n: int = 20000) -> dict[str, float]:
    """Microseconds per decode of each kind (best of 5 runs of n)."""
    import time

    enc, dec = Ros2Encoder(), Ros2Decoder()
    q = np.linspace(-1.0, 1.0, 7)
    payloads = {
        "joint_states": enc.encode("joint_states", {"header": {"stamp": _stamp(1_700_000_000_123_456_789), "frame_id": ""},
                                                    "name": list(Session().joint_names), "position": q.tolist(),
                                                    "velocity": [], "effort": (q * 2).tolist()}),
        "wrench": enc.wrench(1_700_000_000_123_456_789, np.arange(6.0)),
        "state": enc.state(q, q * 3, commanded_joint_position=q.tolist(), sample_time=0.01),
    }
    out = {}
    for kind, payload in payloads.items():
        fn = dec.decoder(kind)
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                fn(payload)
            best = min(best, (time.perf_counter() - t0) / n)
        out[kind] = best * 1e6
    return out


if __name__ == "__main__":
    for kind, us in _benchmark().items():
        print(f"{kind}: {us:.1f} us per message")
