"""The robot's three ROS 2 messages decoded from raw CDR bytes, without ROS.

A payload is what rmw_zenoh puts on the wire and what a ROS 2 MCAP bag stores for message
encoding ``cdr``: the 4-byte encapsulation header (``00 01 00 00``, little-endian plain CDR)
followed by the message. Each type is decoded by mcap-ros2-support's dynamic decoder
(``mcap_ros2._dynamic.generate_dynamic``, a private module: the dependency pin keeps it), built once
per type from a message definition: by default the repository's (``pipeline.robot.simulate``,
the same texts the simulated bags store), or any other definition passed in (the driver's own
``LBRState.msg``, or the definitions a bag stores: ``definitions_from_bag``).

``Ros2Decoder.decode(kind, payload) -> (stamp_ns, values)``, kind one of ``KINDS``:

- ``joint_states`` (sensor_msgs/msg/JointState): header stamp, the 7 positions in ``lbr.JOINTS``
  order (names with or without the ``lbr_`` prefix);
- ``wrench`` (geometry_msgs/msg/WrenchStamped, frame ``lbr_link_ee`` or empty): header stamp,
  (force x, y, z, torque x, y, z);
- ``state`` (lbr_fri_idl/msg/LBRState): no stamp (the message has no header; a caller uses the
  arrival time), 14 values: measured_joint_position then external_torque.

Everything a payload can get wrong raises ``PipelineError`` naming the topic. LBRState has a
fixed size, so a payload whose length does not match the definition (the driver's lbr_fri_idl
version orders or adds fields differently: the repository's definition is not the driver's
field order) is an error instead of silently shifted numbers.

Measured on this machine (2 cores, Python 3.11, ``python -m pipeline.live.ros2_messages``, best
of 5 x 20000): decode of a JointState (7 joints, positions and efforts) 16 us per message
(22 us with other work on both cores), WrenchStamped 9 us, LBRState 15 us, numpy array included.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from ..errors import PipelineError
from ..robot.lbr import JOINTS
from ..robot.session import Session
from ..robot.simulate import JOINT_STATE_MSGDEF, LBR_STATE_MSGDEF, WRENCH_STAMPED_MSGDEF

KINDS = ("joint_states", "wrench", "state")
ROS_TYPES = {"joint_states": "sensor_msgs/msg/JointState", "wrench": "geometry_msgs/msg/WrenchStamped",
             "state": "lbr_fri_idl/msg/LBRState"}
DEFINITIONS = {"joint_states": JOINT_STATE_MSGDEF, "wrench": WRENCH_STAMPED_MSGDEF, "state": LBR_STATE_MSGDEF}
WRENCH_FRAMES = ("", "lbr_link_ee")
N_VALUES = {"joint_states": len(JOINTS), "wrench": 6, "state": 2 * len(JOINTS)}

# lbr_fri_idl/msg/LBRState as the lbr-stack driver defines it (github.com/lbr-stack/lbr_fri_idl,
# msg/LBRState.msg): another field order than the repository's subset, so a live driver's
# payloads need this definition (or the one of the driver's own version), not LBR_STATE_MSGDEF.
LBR_STATE_MSGDEF_LBR_FRI_IDL = """float64 sample_time
int8 session_state
int8 connection_quality
int8 safety_state
int8 operation_mode
int8 drive_state
int8 client_command_mode
int8 overlay_type
int8 control_mode
uint32 time_stamp_sec
uint32 time_stamp_nano_sec
float64[7] measured_joint_position
float64[7] measured_torque
float64[7] commanded_torque
float64[7] external_torque
float64[7] ipo_joint_position
float64 tracking_performance
"""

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
        offset += -offset % size
        offset += size * (t.array_size if t.is_array else 1)
    return 4 + offset


def definitions_from_bag(bag: str | Path, session: Session | None = None) -> dict[str, str]:
    """The message definitions a ROS 2 MCAP bag stores for the session's three topics (only those
    present), keyed by kind: to decode live payloads of the same driver as that bag."""
    from mcap.reader import make_reader

    session = session or Session()
    wanted = {session.joint_states_topic: "joint_states", session.wrench_topic: "wrench", session.state_topic: "state"}
    out: dict[str, str] = {}
    try:
        with open(bag, "rb") as f:
            summary = make_reader(f).get_summary()
    except (OSError, ValueError, EOFError) as exc:
        raise PipelineError(f"{bag}: cannot read the bag ({type(exc).__name__}: {exc})") from None
    if summary is None:
        raise PipelineError(f"{bag}: not a complete MCAP file (no summary: truncated?)")
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        kind = wanted.get(ch.topic)
        if kind is None or schema is None:
            continue
        if schema.name != ROS_TYPES[kind]:
            raise PipelineError(f"{bag}: topic {ch.topic} has schema {schema.name}, expected {ROS_TYPES[kind]}")
        out[kind] = schema.data.decode()
    return out


class Ros2Decoder:
    """Decoders of the three message types, each built once; ``decode`` is thread-safe (no state
    but a small cache of joint-name orders)."""

    def __init__(self, session: Session | None = None, definitions: Mapping[str, str] | None = None):
        from mcap_ros2._dynamic import generate_dynamic

        session = session or Session()
        self.topics = {"joint_states": session.joint_states_topic, "wrench": session.wrench_topic,
                       "state": session.state_topic}
        defs = dict(DEFINITIONS)
        for kind, text in (definitions or {}).items():
            if kind not in KINDS:
                raise PipelineError(f"message definitions: unknown kind {kind!r} (one of {', '.join(KINDS)})")
            defs[kind] = text
        self.definitions = defs
        self._raw: dict[str, Callable] = {}
        for kind in KINDS:
            ros_type = ROS_TYPES[kind]
            try:
                self._raw[kind] = generate_dynamic(ros_type, defs[kind])[ros_type]
            except Exception as exc:  # the vendored rosidl parser raises assorted types
                raise PipelineError(f"topic {self.topics[kind]}: the {ros_type} definition does not parse "
                                    f"({type(exc).__name__}: {exc})") from None
        self._state_size = _fixed_size(ROS_TYPES["state"], defs["state"])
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
        return self._parse(kind, payload)

    # -- per kind ---------------------------------------------------------------------------------

    def _parse(self, kind: str, payload: bytes):
        if len(payload) < 4 or payload[1] not in (0, 1):
            raise PipelineError(f"topic {self.topics[kind]}: not a plain CDR payload ({len(payload)} bytes, "
                                f"header {bytes(payload[:4]).hex() or 'none'})")
        try:
            return self._raw[kind](payload)
        except Exception as exc:  # struct.error, IndexError, UnicodeDecodeError, ValueError, ...
            raise PipelineError(f"topic {self.topics[kind]}: cannot decode {len(payload)} bytes as "
                                f"{ROS_TYPES[kind]} ({type(exc).__name__}: {exc})") from None

    def _joint_states(self, payload: bytes) -> tuple[int, np.ndarray]:
        m = self._parse("joint_states", payload)
        names = tuple(m.name)
        order = self._orders.get(names)
        if order is None:
            order = self._order(names, len(m.position))
        position = m.position
        stamp = m.header.stamp
        return stamp.sec * 1_000_000_000 + stamp.nanosec, np.array([position[k] for k in order], dtype=float)

    def _order(self, names: tuple[str, ...], n_positions: int) -> list[int]:
        topic = self.topics["joint_states"]
        index = {n: i for i, n in enumerate(names)}
        order = []
        for j in JOINTS:
            k = index.get(f"lbr_{j}", index.get(j))
            if k is None:
                raise PipelineError(f"topic {topic}: joint lbr_{j} ({j}) is missing (names: {', '.join(names) or 'none'})")
            if k >= n_positions:
                raise PipelineError(f"topic {topic}: {len(names)} joint names but {n_positions} positions")
            order.append(k)
        if len(self._orders) < 64:
            self._orders[names] = order
        return order

    def _wrench(self, payload: bytes) -> tuple[int, np.ndarray]:
        m = self._parse("wrench", payload)
        frame = m.header.frame_id
        if frame not in WRENCH_FRAMES:
            raise PipelineError(f"topic {self.topics['wrench']} is in frame {frame!r}, expected lbr_link_ee (the flange)")
        f, t = m.wrench.force, m.wrench.torque
        stamp = m.header.stamp
        return stamp.sec * 1_000_000_000 + stamp.nanosec, np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=float)

    def _state(self, payload: bytes) -> tuple[None, np.ndarray]:
        size = self._state_size
        if size is not None and not size <= len(payload) <= size + 3:
            raise PipelineError(f"topic {self.topics['state']}: a {len(payload)}-byte LBRState, but the definition in use "
                                f"gives {size} bytes (the driver's lbr_fri_idl has other fields: pass its LBRState.msg)")
        m = self._parse("state", payload)
        q, tau = m.measured_joint_position, m.external_torque
        if len(q) != len(JOINTS) or len(tau) != len(JOINTS):
            raise PipelineError(f"topic {self.topics['state']}: {len(q)} joint positions and {len(tau)} external "
                                f"torques, expected {len(JOINTS)}")
        return None, np.array([*q, *tau], dtype=float)


class Ros2Encoder:
    """CDR payloads (with their header) from message dicts, by the same definitions: for test
    publishers and for tests of the decoder. Fields left out take their zero/default value."""

    def __init__(self, definitions: Mapping[str, str] | None = None):
        from mcap_ros2._dynamic import serialize_dynamic

        defs = {**DEFINITIONS, **(definitions or {})}
        self._encode = {kind: serialize_dynamic(ROS_TYPES[kind], defs[kind])[ROS_TYPES[kind]] for kind in KINDS}

    def encode(self, kind: str, message: Mapping) -> bytes:
        return self._encode[kind](message)

    def joint_state(self, stamp_ns: int, positions, names=None) -> bytes:
        names = list(names) if names is not None else [f"lbr_{j}" for j in JOINTS]
        return self.encode("joint_states", {"header": {"stamp": _stamp(stamp_ns), "frame_id": ""}, "name": names,
                                            "position": [float(v) for v in positions], "velocity": [], "effort": []})

    def wrench(self, stamp_ns: int, values, frame_id: str = "lbr_link_ee") -> bytes:
        v = [float(x) for x in values]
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
                                                    "name": [f"lbr_{j}" for j in JOINTS], "position": q.tolist(),
                                                    "velocity": [], "effort": (q * 2).tolist()}),
        "wrench": enc.wrench(1_700_000_000_123_456_789, np.arange(6.0)),
        "state": enc.state(q, q * 3, commanded_joint_position=q.tolist(), sample_time=0.005),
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
