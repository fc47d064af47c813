"""A robot session's calibration and the geometry between the robot and the model.

Frames (all right-handed):
- robot base: the iiwa's link 0;
- shoulder frame: the model's ground axes at the glenohumeral centre, placed in the base by
  ``shoulder_in_base`` and a rotation about the base x axis (``shoulder_rotation_x_deg``: 90 deg
  turns the model's y-up into the base's z-up);
- flange: the iiwa's flange; the brace holds the elbow centre at ``flange_to_elbow`` (flange
  frame) and fixes the humerus axes relative to the flange (``humerus_in_flange``: the humerus
  frame's axes, as columns, in flange coordinates);
- elbow frame (the model's convention, as the RMR stage applies it): origin the elbow centre,
  x_el towards the GH centre, z_el the humerus z made perpendicular to x_el, y_el = z_el x x_el.

Defaults follow docs/method/robot.md, except where the text is silent: the brace orientation
(flange x along the humerus towards the shoulder, flange z into the arm from its front) and the
offset 0.055 m (brace 0.02 m + sensor 0.035 m) along flange z.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline.errors import FileError, PipelineError, SettingError
from pipeline.inputs import read_regular
from pipeline.kernels import lbr
from pipeline.kernels.lbr import JOINTS
from pipeline.robot.limits import MAX_ELBOW_FROM_FLANGE_M, MAX_SHOULDER_FROM_BASE_M, MAX_STIFFNESS_N_PER_M
from pipeline.models.shoulder import rotation_x
from pipeline.safety import Safety, SafetyError


@dataclass(frozen=True)
class Session:
    # robot.md's (-0.9, 0, 0.62) puts abduction beyond 55 deg out of reach with this brace
    # (measured: IK fails from t = 7.6 s of a 10 s abduction, and its 80 deg start is unreachable);
    # 10 cm closer and 7 cm lower every exercise keeps A4 at least 59 deg from its singularity.
    shoulder_in_base: tuple[float, float, float] = (-0.8, 0.0, 0.55)  # m
    shoulder_rotation_x_deg: float = 90.0
    flange_to_elbow: tuple[float, float, float] = (0.0, 0.0, 0.055)  # m, flange frame
    # Humerus axes in the flange frame (columns): the brace on the front of the upper arm, flange
    # z pointing into the arm (z_f = -x_h), flange x along the humerus towards the shoulder
    # (x_f = y_h). With robot.md's shoulder placement every exercise is within the iiwa's reach
    # and joint limits this way; a brace on the lateral side is not (measured, see the tests).
    humerus_in_flange: tuple[tuple[float, float, float], ...] = ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (-1.0, 0.0, 0.0))
    load: str = "no-load"  # which model: "no-load" or "2kg"
    # The patient's own model (an .osim file, e.g. from `pipeline model scale`; in a session file,
    # relative to the file's folder): ingest makes it the recording's model instead of the
    # dataset's one for ``load``. Empty: the dataset's.
    model: str = ""
    robot: str = "iiwa7"  # the arm: iiwa7 (R800), iiwa14 (R820), med7 (R800) or med14 (R820)
    # The stack's robot_name: the topics' namespace and the joint names' prefix (lbr_A1 ...).
    robot_name: str = "lbr"
    # The seven joint names as the driver publishes them; empty: the stack's, with the
    # <robot_name>_ prefix (rolling since 2024-10) or without it (A1 ..: every release tag).
    joints: tuple[str, ...] = ()
    # The frame of the driver's wrench; empty: the stack's, <robot_name>_link_ee (rolling) or
    # <robot_name>/link_ee (the releases' lbr_controllers.yaml).
    wrench_frame: str = ""
    # Topics; empty: the stack's own names under /<robot_name>/.
    joint_states_topic: str = ""
    wrench_topic: str = ""
    state_topic: str = ""
    # The wrench topic is the driver's estimate from the external torques (dead-band, lag) unless a
    # real force-torque sensor publishes it; only then is it the forces' default source.
    force_torque_sensor: bool = False
    # The stream's rate as configured (controller_manager update_rate, Hz); 0: from the stamps
    # alone. Set, the stamps must agree with it.
    rate_hz: float = 0.0
    # Which lbr_fri_idl branch the driver was built with: fri-1, fri-2, or auto (a live stream's
    # LBRState is recognised by its size; a bag is decoded by the definition it stores).
    lbr_state: str = "auto"
    # Whose session it was, as the lab codes its patients (for reports: a code, not a name; the
    # recordings travel with it).
    patient: str = ""
    exercise: str = ""  # what the session was (for reports): abduction, flexion, ...
    stiffness_n_per_m: float = 0.0  # the impedance controller's positional stiffness (for reports); 0: unknown
    max_gap_s: float = 0.05  # a longer gap in a topic is an error
    # The low-delay estimator (pipeline.kernels.kalman; kinematics.method and forces.method "kalman", live
    # mode's default): measurement noise and process noise. The defaults are for the stack's
    # encoders and joint torque sensors as the simulator models them (2e-5 rad, 0.1 N m, 1 sigma).
    angle_noise_rad: float = 5e-5  # the glenohumeral angles' noise, 1 sigma (measured 3.1-4.5e-5 rad)
    # White jerk, rad^2/s^5: the estimate's -3 dB point 15 Hz at 100 Hz, 18 Hz at 200 Hz; within 1.3 %
    # in gain and 3.2 ms in delay up to 2 Hz (voluntary arm movement lies below it).
    angle_jerk_psd: float = 0.1
    wrench_noise: float = 0.3  # N, N m: the elbow wrench from one torque sample, 1 sigma (measured 0.14-0.28)
    # White change of force rate, N^2/s^3: -3 dB at 9.8 Hz (100 Hz), group delay 3.7 ms at 1 Hz.
    wrench_accel_psd: float = 1000.0
    # The patient's safety profile (a [safety] table): each tendon's strain threshold, the
    # warning margin and horizon, the force the robot may add (pipeline.safety).
    safety: Safety = Safety()

    def __post_init__(self):
        ns = f"/{self.robot_name}"
        for name, default in (("joint_states_topic", f"{ns}/joint_states"),
                              ("wrench_topic", f"{ns}/force_torque_broadcaster/wrench"), ("state_topic", f"{ns}/state")):
            if not getattr(self, name):
                object.__setattr__(self, name, default)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints as the session names them, else as the stack's rolling branch does:
        ``<robot_name>_A1`` ... ``_A7``."""
        return self.joints or tuple(f"{self.robot_name}_{j}" for j in JOINTS)

    @property
    def joint_name_sets(self) -> tuple[tuple[str, ...], ...]:
        """The joint names a JointState of this session may carry, in order of preference: the
        session's, else the stack's with the prefix (rolling) and without it (releases)."""
        return (self.joints,) if self.joints else (self.joint_names, JOINTS)

    @property
    def link_ee_frame(self) -> str:
        """The frame the driver's wrench is in: the session's, else rolling's
        ``<robot_name>_link_ee`` (the flange)."""
        return self.wrench_frame or f"{self.robot_name}_link_ee"

    @property
    def wrench_frames(self) -> tuple[str, ...]:
        """Every frame name the flange has in this session's wrench: the session's, else the
        stack's two spellings; "" (no frame given) is taken as the flange too."""
        if self.wrench_frame:
            return (self.wrench_frame, "")
        return (f"{self.robot_name}_link_ee", f"{self.robot_name}/link_ee", "")

    @cached_property
    def arm(self) -> "lbr.Arm":
        """The arm's kinematics (:mod:`pipeline.kernels.lbr`)."""
        return lbr.arm(self.robot)

    @cached_property
    def R_base_shoulder(self) -> np.ndarray:
        return rotation_x(self.shoulder_rotation_x_deg)

    @cached_property
    def R_flange_humerus(self) -> np.ndarray:
        R = np.array(self.humerus_in_flange, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise PipelineError("session humerus_in_flange: expected a 3 x 3 rotation matrix")
        return R

    @classmethod
    def from_dict(cls, doc: Mapping[str, object], where: str = "session") -> "Session":
        """A session from its settings (a session file's, or a recording's metadata), each checked
        against :data:`SETTINGS`: the first wrong one is a one-line error naming ``where`` (the
        file) and the setting."""
        known = {f.name for f in fields(cls)}
        if not isinstance(doc, Mapping):
            raise PipelineError(f"{where}: expected session settings (NAME = VALUE), got {_shown(doc)}")
        unknown = sorted(set(doc) - known)
        if unknown:
            raise PipelineError(f"{where}: unknown session setting {unknown[0]!r} (known: {', '.join(sorted(known))})")
        values: dict[str, Any] = {}
        for key, value in doc.items():
            try:
                values[key] = SETTINGS[key].parse(value)
            except _Bad as bad:
                raise SettingError(bad.setting or key, str(bad), where) from None
        # Built afresh, not replaced in a default: the topics follow robot_name unless given.
        session = cls(**values)
        topics = ("joint_states_topic", "wrench_topic", "state_topic")
        for i, a in enumerate(topics):
            for b in topics[i + 1:]:
                if getattr(session, a) == getattr(session, b):
                    raise PipelineError(f"{where}: session settings {a!r} and {b!r} are both {getattr(session, a)!r}: "
                                        "one topic holds one kind of message")
        return session

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str], source: str | Path | None = None) -> "Session":
        """The calibration a robot recording carries in its metadata (``ingest ros2`` writes it):
        the one place its JSON is parsed, so that text which is not JSON, too deeply nested or
        not an object is a one-line error naming ``source`` (the recording) and the key."""
        where = f"{source}: metadata recording.session" if source else "metadata recording.session"
        if "session" not in meta:
            raise PipelineError(f"{where}: a robot recording needs its 'session' calibration (ingest ros2 writes it)")
        text = meta["session"]
        try:
            doc = json.loads(text)
        except (ValueError, TypeError):
            raise PipelineError(f"{where}: not valid JSON") from None
        except RecursionError:
            raise PipelineError(f"{where}: JSON nested too deeply to be session settings") from None
        if not isinstance(doc, dict):
            raise PipelineError(f"{where}: expected a JSON object of session settings, got {_shown(doc)[:80]}")
        return cls.from_dict(doc, where)

    @classmethod
    def of_recording(cls, meta: Mapping[str, str], source: str | Path | None = None) -> "Session | None":
        """A robot recording's session (:meth:`from_metadata`); None for a motion-capture trial."""
        if meta.get("dataset") != "robot":
            return None
        return cls.from_metadata(meta, source)

    @classmethod
    def from_toml(cls, path: str | Path) -> "Session":
        path = Path(path)
        session = cls.from_dict(_read_toml(path), str(path))
        if session.model:
            # A relative path is the session folder's and must stay in it (a shared session file
            # cannot send a reader elsewhere with ../); an absolute one is taken as written.
            folder = path.parent.resolve()
            file = (folder / session.model).resolve()
            if not Path(session.model).is_absolute() and not file.is_relative_to(folder):
                raise SettingError("model", f" {session.model!r} leaves the session file's folder ({file}); give a path "
                                            "inside it, or an absolute one", path)
            if not file.is_file():
                what = ("is a folder, not a model file" if file.is_dir() else "is not a regular file"
                        if file.exists() else "no such file")
                raise SettingError("model", f" {session.model!r}: {what} ({file})", path)
            object.__setattr__(session, "model", str(file))
        return session

    # --- robot <-> shoulder -------------------------------------------------------------

    def to_shoulder(self, p_base: np.ndarray) -> np.ndarray:
        return self.R_base_shoulder.T @ (np.asarray(p_base) - np.asarray(self.shoulder_in_base))

    def to_base(self, p_shoulder: np.ndarray) -> np.ndarray:
        return np.asarray(self.shoulder_in_base) + self.R_base_shoulder @ np.asarray(p_shoulder)

    def humerus_from_flange(self, p_flange: np.ndarray, R_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(humerus rotation, elbow centre) in the shoulder frame from the flange pose in the base."""
        R_sh = self.R_base_shoulder.T @ R_flange @ self.R_flange_humerus
        elbow = self.to_shoulder(p_flange + R_flange @ np.asarray(self.flange_to_elbow))
        return R_sh, elbow

    def flange_from_humerus(self, R_sh: np.ndarray, elbow_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The flange pose (base) that holds the humerus at R_sh with the elbow centre at elbow_s."""
        R_flange = self.R_base_shoulder @ R_sh @ self.R_flange_humerus.T
        p_flange = self.to_base(elbow_s) - R_flange @ np.asarray(self.flange_to_elbow)
        return p_flange, R_flange


def _read_toml(path: Path) -> dict:
    """A session file's settings; a file that is missing, a folder, not UTF-8 text or not TOML
    is a one-line error naming it (and the line, where TOML says which)."""
    raw = read_regular(path, "session config not found", "is a folder, not a session config (SESSION.toml)")
    try:
        text = raw.decode("utf-8-sig")  # a UTF-8 byte-order mark (Windows editors) is harmless
    except UnicodeDecodeError:
        utf16 = raw[:2] in (b"\xff\xfe", b"\xfe\xff")
        raise FileError(path, f"not a session config: {'UTF-16' if utf16 else 'binary or non-UTF-8'} text "
                              f"(a TOML file is UTF-8)") from None
    try:
        return tomllib.loads(text)
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively: x = [[[[... a few thousand
        # deep exhausts Python's stack. No session setting nests more than two deep.
        raise FileError(path, "not a session config: arrays or tables nested too deeply") from None
    except tomllib.TOMLDecodeError as exc:
        # tomllib says "... (at line L, column C)" and has no attribute for it (before Python
        # 3.14): the line goes where every error puts it.
        found = re.search(r"\(at line (\d+), column \d+\)$", str(exc))
        reason = str(exc)[:found.start()].strip() if found else str(exc)
        raise FileError(path, f"not valid TOML ({reason})", line=int(found.group(1)) if found else None) from None


# --- the session settings' types and ranges --------------------------------------------


class _Bad(Exception):
    """What is wrong with a setting's value, as the rest of its one-line error (after the key;
    ``setting``: the key itself where it is one of a table's, ``safety.horizon_s``)."""

    def __init__(self, detail: str, setting: str | None = None):
        super().__init__(detail)
        self.setting = setting


def _shown(value: object) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"  # as the file says it
    kinds = {str: "a string", list: "a list", dict: "a table"}
    kind = next((k for t, k in kinds.items() if isinstance(value, t)), type(value).__name__)
    return f"{kind} {value!r}" if not isinstance(value, dict) else kind


def _number(value: object) -> float:
    # bool is an int in Python, and TOML's true is never meant as 1.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Bad(f": expected a number, got {_shown(value)}")
    if not math.isfinite(value):
        raise _Bad(f": {value} is not a finite number")
    return float(value)


@dataclass(frozen=True)
class Number:
    """A finite number, at least ``minimum`` (above it when ``above``) and at most ``maximum``;
    with ``or_zero``, 0 too (a setting whose 0 means "not given"). The range is what is physical
    (what the sensors, the stack and the estimator can have), so an absurd value is refused where
    it is written, not as an overflow or an unsolvable filter later."""

    minimum: float | None = None
    above: bool = False
    note: str = ""  # what the range means, for the error
    maximum: float | None = None
    or_zero: bool = False
    unit: str = ""

    def parse(self, value: object) -> float:
        x = _number(value)
        if self.or_zero and x == 0:
            return x
        low = self.minimum is not None and (x <= self.minimum if self.above else x < self.minimum)
        if low or (self.maximum is not None and x > self.maximum):
            raise _Bad(f" must be {self._range(x)}{'' if self.or_zero else self.note}, got {x:g}")
        return x

    def _range(self, x: float) -> str:
        if self.minimum is None or self.maximum is None:
            if self.maximum is not None:
                return f"at most {self.maximum:g}"
            if self.minimum == 0:
                return "positive" if self.above else "0 or more"
            return f"{'above' if self.above else 'at least'} {self.minimum:g}"
        span = f"{'above' if self.above else 'from'} {self.minimum:g} to {self.maximum:g}{self.unit}"
        # Below 0 (or at it, where 0 is not allowed) the sign is the first thing wrong.
        if self.or_zero:  # the note says what 0 means
            return f"0 or more: 0{self.note} or {span}" if x < 0 else f"0{self.note} or {span}"
        if self.minimum == 0 and not self.above and x < 0:
            return f"0 or more ({span})"
        if self.minimum >= 0 and x <= 0:
            return f"positive ({span})"
        return span


@dataclass(frozen=True)
class Vector:
    """``size`` finite numbers; with ``max_norm``, a position at most that far from the origin
    (m: a few metres from the robot base for the shoulder, a brace's size for the elbow offset)."""

    size: int
    max_norm: float | None = None
    note: str = ""
    origin: str = "the origin"  # what the position is from, for the error

    def parse(self, value: object) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)) or len(value) != self.size:
            raise _Bad(f": expected {self.size} numbers [x, y, z], got {_shown(value)}")
        try:
            x = tuple(_number(v) for v in value)
        except _Bad as bad:
            raise _Bad(f": {value!r}{bad}") from None
        if self.max_norm is not None:
            with np.errstate(over="ignore"):
                norm = float(np.linalg.norm(x))
            if not norm <= self.max_norm:
                far = f"{norm:g} m from {self.origin}" if math.isfinite(norm) else f"far from {self.origin}"
                raise _Bad(f": {list(x)} is {far}, beyond {self.max_norm:g} m{self.note}")
        return x


@dataclass(frozen=True)
class Rotation:
    """A 3 x 3 rotation matrix, its rows as lists."""

    def parse(self, value: object) -> tuple[tuple[float, ...], ...]:
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise _Bad(f": expected a 3 x 3 rotation matrix (3 rows of 3 numbers), got {_shown(value)}")
        rows = tuple(Vector(3).parse(row) for row in value)
        R = np.array(rows)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise _Bad(": expected a 3 x 3 rotation matrix (orthonormal, determinant +1)")
        return rows


@dataclass(frozen=True)
class Flag:
    def parse(self, value: object) -> bool:
        if not isinstance(value, bool):
            raise _Bad(f": expected true or false, got {_shown(value)}")
        return value


# ROS 2's name tokens: ASCII letters, digits and _, not starting with a digit; a topic is an
# absolute name of such tokens. Another name is no topic the stack can have published.
_ROS_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"


MAX_TEXT = 4096  # PATH_MAX: the model setting is a path


@dataclass(frozen=True)
class Text:
    """A string (printable, at most MAX_TEXT characters); with ``choices``, one of them; with
    ``ros_name``, a ROS name token; with ``topic``, empty (the stack's default) or an absolute
    ROS topic name."""

    choices: tuple[str, ...] = ()
    ros_name: bool = False
    topic: bool = False
    frame: bool = False  # a tf frame name: ROS name tokens joined by /

    def parse(self, value: object) -> str:
        if not isinstance(value, str):
            raise _Bad(f": expected a string, got {_shown(value)}")
        if not value.isprintable() or len(value) > MAX_TEXT:
            # A name is shown in reports and kept in recordings: a line break, a NUL or a
            # megabyte in it is no name.
            raise _Bad(f" is {value[:80]!r}, expected printable text of at most {MAX_TEXT} characters")
        if self.choices and value not in self.choices:
            raise _Bad(f" is {value!r}, expected one of {', '.join(self.choices)}")
        if self.ros_name and not re.fullmatch(_ROS_TOKEN, value):
            raise _Bad(f" is {value[:80]!r}, expected a ROS name (ASCII letters, digits, _; not starting with a digit)")
        if self.frame and value and not re.fullmatch(f"{_ROS_TOKEN}(/{_ROS_TOKEN})*", value):
            raise _Bad(f" is {value[:80]!r}, expected a frame name (NAME or NAME/NAME..., each NAME ASCII letters, "
                       "digits, _), or empty for the stack's own")
        if self.topic and value and not re.fullmatch(f"(/{_ROS_TOKEN})+", value):
            raise _Bad(f" is {value[:80]!r}, expected a ROS topic (/NAME/..., each NAME ASCII letters, digits, _; "
                       "not starting with a digit), or empty for the stack's own")
        return value


@dataclass(frozen=True)
class Names:
    """``size`` distinct ROS names (the joints, in the order A1 .. A7), or none: the stack's."""

    size: int

    def parse(self, value: object) -> tuple[str, ...]:
        if not isinstance(value, (list, tuple)) or len(value) not in (0, self.size):
            raise _Bad(f": expected {self.size} joint names [\"A1\", ..., \"A7\"] (or [] for the stack's), "
                       f"got {_shown(value)}")
        names = tuple(Text(ros_name=True).parse(v) for v in value)
        if len(set(names)) != len(names):
            raise _Bad(f": {list(names)} names a joint twice")
        return names


@dataclass(frozen=True)
class SafetyTable:
    """The ``[safety]`` table (:class:`pipeline.safety.Safety`), each of its settings checked."""

    def parse(self, value: object) -> Safety:
        try:
            return Safety.from_table(value)
        except SafetyError as bad:
            raise _Bad(bad.detail, f"safety.{bad.name}" if bad.name else "safety") from None


# Every session setting's type and range: what a session file and a recording's metadata are
# checked against (Session.from_dict). A setting added to Session needs its row here.
# The ranges (docs/method/robot.md): the iiwa reaches 0.80-0.82 m and the upper arm is 0.32 m,
# so a shoulder beyond 2 m of the base cannot wear the brace; the brace and sensor are 0.055 m,
# so an elbow beyond 0.5 m of the flange is no brace; the stack runs at 100 to 1000 Hz (10 kHz
# allows for any rig); an angle is within one turn either way. The estimator's noises and psds
# span many decades around the stack's sensors (encoders 2e-5 rad, torques 0.1 N m) and the
# steady-state Kalman design solves over all of them at 1 Hz to 10 kHz (measured); far outside,
# the covariances overflow or vanish in double precision.
SETTINGS: dict[str, Number | Vector | Rotation | Flag | Text | Names | SafetyTable] = {
    "shoulder_in_base": Vector(3, max_norm=MAX_SHOULDER_FROM_BASE_M, origin="the robot base", note=" (the shoulder must be within the arm's reach)"),
    "shoulder_rotation_x_deg": Number(minimum=-360, maximum=360, unit=" deg"),
    "flange_to_elbow": Vector(3, max_norm=MAX_ELBOW_FROM_FLANGE_M, origin="the flange", note=" (the brace holds the elbow near it)"),
    "humerus_in_flange": Rotation(),
    "load": Text(choices=("no-load", "2kg")),
    "model": Text(),
    "robot": Text(choices=tuple(lbr.ARMS)),
    "robot_name": Text(ros_name=True),
    "joints": Names(len(JOINTS)),
    "wrench_frame": Text(frame=True),
    "joint_states_topic": Text(topic=True),
    "wrench_topic": Text(topic=True),
    "state_topic": Text(topic=True),
    "force_torque_sensor": Flag(),
    "rate_hz": Number(minimum=1, maximum=10000, or_zero=True, unit=" Hz", note=" (from the stamps)"),
    "lbr_state": Text(choices=("auto", "fri-1", "fri-2")),
    "patient": Text(),
    "exercise": Text(),
    "stiffness_n_per_m": Number(minimum=0, maximum=MAX_STIFFNESS_N_PER_M, unit=" N/m", note=" (0: unknown)"),
    # A gap shorter than a sample period at the stack's fastest rate (1 ms) is every step.
    "max_gap_s": Number(minimum=1e-3, maximum=3600, unit=" s"),
    "angle_noise_rad": Number(minimum=1e-8, maximum=0.1, unit=" rad"),
    "angle_jerk_psd": Number(minimum=1e-6, maximum=1e6, unit=" rad^2/s^5"),
    "wrench_noise": Number(minimum=1e-3, maximum=100, unit=" N, N m"),
    "wrench_accel_psd": Number(minimum=1e-3, maximum=1e9, unit=" N^2/s^3"),
    "safety": SafetyTable(),
}
assert set(SETTINGS) == {f.name for f in fields(Session)}, "every session setting needs its row in SETTINGS"


def session_labels(meta: Mapping[str, str]) -> dict[str, Any]:
    """A robot recording's exercise, stiffness (N/m) and robot model, from its metadata: the
    session config's, or the simulator's record (None when unknown). The one reading of them,
    for the reports and the views."""
    sim = json.loads(meta.get("simulation", "{}"))
    # Recordings ingested before the metadata had these keys: the simulator's record alone.
    stiffness = meta.get("stiffness_n_per_m") or sim.get("stiffness")
    robot = meta.get("robot") or sim.get("robot") or json.loads(meta.get("session", "{}")).get("robot")
    return {"exercise": meta.get("exercise") or sim.get("exercise") or None,
            "stiffness_N_per_m": float(stiffness) if stiffness not in (None, "") else None, "robot": robot or None}
