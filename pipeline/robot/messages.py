"""The ROS 2 messages of the lbr_fri_ros2_stack, as its bags store them and rmw_zenoh carries them.

Field lists are those of the packages' own .msg files: ``lbr_fri_idl/msg/LBRState`` of the
lbr-stack/lbr_fri_idl repository on its two branches (``fri-1``, the default for FRI 1.15, and
``fri-2``, which has no ``commanded_joint_position``), ``sensor_msgs/msg/JointState``,
``geometry_msgs/msg/WrenchStamped`` and their dependencies (std_msgs/Header,
builtin_interfaces/Time, geometry_msgs/Wrench, geometry_msgs/Vector3). The .msg files' comments
are left out: they do not change a byte of the CDR, and a decoder reads a bag's own stored text.

Live mode's guidance sends ``lbr_fri_idl/msg/LBRWrenchCommand`` (the stack's wrench command)
and ``shoulder_strain_msgs/msg/StrainGuidance``, whose .msg file is shipped in
``schemas/ros2/shoulder_strain_msgs`` (read from there, comments and all).

A bag stores a type's definition as rosbag2 joins it (:func:`joined`): the type's own text, then
for each dependency, depth first and each once, a line of 80 ``=``, ``MSG: pkg/Name`` and its
text.

LBRState has only fixed-size fields, so its CDR payload has a fixed length, and the length says
which branch wrote it (:func:`lbr_state_variant`): 372 bytes for fri-1, 316 for fri-2 (the 4-byte
encapsulation header included).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
LBR_STATE = "lbr_fri_idl/msg/LBRState"
# What live mode sends (--guide wrench, --guide advise): the stack's wrench command, and this
# project's own guidance message (schemas/ros2/shoulder_strain_msgs, a ROS 2 package a lab's
# workspace builds).
LBR_WRENCH_COMMAND = "lbr_fri_idl/msg/LBRWrenchCommand"
STRAIN_GUIDANCE = "shoulder_strain_msgs/msg/StrainGuidance"
STRAIN_GUIDANCE_MSG = Path(__file__).resolve().parents[2] / "schemas" / "ros2" / "shoulder_strain_msgs" / "msg" / "StrainGuidance.msg"

# Each type's own fields, and the types it refers to (in the order its fields name them).
_OWN: dict[str, tuple[str, tuple[str, ...]]] = {
    "builtin_interfaces/msg/Time": ("int32 sec\nuint32 nanosec\n", ()),
    "std_msgs/msg/Header": ("builtin_interfaces/Time stamp\nstring frame_id\n", ("builtin_interfaces/msg/Time",)),
    JOINT_STATE: ("std_msgs/Header header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
                  ("std_msgs/msg/Header",)),
    "geometry_msgs/msg/Vector3": ("float64 x\nfloat64 y\nfloat64 z\n", ()),
    "geometry_msgs/msg/Wrench": ("Vector3  force\nVector3  torque\n", ("geometry_msgs/msg/Vector3",)),
    WRENCH_STAMPED: ("std_msgs/Header header\nWrench wrench\n", ("std_msgs/msg/Header", "geometry_msgs/msg/Wrench")),
    # The same two fields on both lbr_fri_idl branches (fri-1 e422bff2, fri-2 a54bc110): the
    # joint positions the overlay holds (the stack's own demo sends the measured ones) and the
    # wrench, N and N m.
    LBR_WRENCH_COMMAND: ("float64[7] joint_position\nfloat64[6] wrench\n", ()),
    STRAIN_GUIDANCE: (STRAIN_GUIDANCE_MSG.read_text(), ("std_msgs/msg/Header", "geometry_msgs/msg/Vector3")),
}

_LBR_STATE_HEAD = """float64 sample_time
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
"""
_LBR_STATE_TAIL = """float64[7] measured_torque
float64[7] commanded_torque
float64[7] external_torque
float64[7] ipo_joint_position
float64 tracking_performance
"""
LBR_STATE_DEFINITIONS = {
    "fri-1": _LBR_STATE_HEAD + "float64[7] commanded_joint_position\n" + _LBR_STATE_TAIL,
    "fri-2": _LBR_STATE_HEAD + _LBR_STATE_TAIL,
}
# CDR payload sizes, encapsulation header included: 4 + 8 + 8 x 1 + 2 x 4 + n x 7 x 8 + 8.
LBR_STATE_SIZES = {"fri-1": 372, "fri-2": 316}
SEPARATOR = "=" * 80


def joined(ros_type: str) -> str:
    """The definition of ``ros_type`` with its dependencies, as rosbag2 stores it in a bag."""
    if ros_type == LBR_STATE:
        return LBR_STATE_DEFINITIONS["fri-1"]
    own, _ = _OWN[ros_type]
    parts, seen = [own], {ros_type}

    def visit(t: str) -> None:
        for dep in _OWN[t][1]:
            if dep in seen:
                continue
            seen.add(dep)
            pkg, _, name = dep.split("/")
            parts.append(f"\n{SEPARATOR}\nMSG: {pkg}/{name}\n{_OWN[dep][0]}")
            visit(dep)

    visit(ros_type)
    return "".join(parts)


def definition(ros_type: str, fri: str = "fri-1") -> str:
    """The stored definition of one of the stack's three types (LBRState of branch ``fri``)."""
    if ros_type == LBR_STATE:
        return LBR_STATE_DEFINITIONS[fri]
    return joined(ros_type)


def lbr_state_variant(payload_size: int) -> str | None:
    """``fri-1`` or ``fri-2`` from an LBRState payload's length, or None for a length neither
    branch writes. A serializer may pad the end to a multiple of 8 (4 more bytes here)."""
    for name, size in LBR_STATE_SIZES.items():
        if payload_size in (size, size + 4):
            return name
    return None


@cache
def type_hash(ros_type: str, fri: str = "fri-1") -> str:
    """The type's RIHS01 hash (REP-2011's type description hash, which Jazzy and later put in a
    bag's metadata and in rmw_zenoh's keys), computed by rosbags' type system from the
    definitions here (LBRState of branch ``fri``); for the standard types it equals what rosidl
    generates (a test holds JointState's and WrenchStamped's to Jazzy's)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types: dict = {}
    for name in (*_OWN, LBR_STATE):
        text = _OWN[name][0] if name in _OWN else LBR_STATE_DEFINITIONS[fri]
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store.hash_rihs01(ros_type)
