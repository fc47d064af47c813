"""What live mode tells the robot (``pipeline live --guide advise|wrench``): each frame's guidance
as a message a lab's own node can use, and with ``wrench`` the restoring force as the stack's
wrench command, under a watchdog that sends a zero command on any doubt.

**A research tool, not a certified safety function.** The robot's own safety configuration (its
Cartesian impedance limits, the Sunrise application's monitoring) is what keeps a patient safe;
this adds a small force on top of it and takes it away whenever it cannot vouch for it.

Sent over Zenoh with rmw_zenoh's keys and attachments (:mod:`.zenoh_io`), so that ROS 2 nodes on
rmw_zenoh receive them as any topic, under the robot's namespace ``/<robot_name>/``:

- ``strain_guidance``, ``shoulder_strain_msgs/msg/StrainGuidance`` (``--guide advise`` and
  ``wrench``): margins, zones, times to threshold, the way back and the restoring force of the
  frame (the definition is shipped in ``schemas/ros2/shoulder_strain_msgs``);
- ``command/wrench``, ``lbr_fri_idl/msg/LBRWrenchCommand`` (``--guide wrench`` only): the frame's
  measured joint positions, as the stack's own wrench demo sends them, and the restoring force in
  the flange frame (the FRI wrench overlay's frame for a robot application without a tool), with
  no torque (the 5.5 cm from the flange to the elbow makes at most 0.55 N m at 10 N, left out).

The force of a command is zero, whatever the guidance says, when the estimate is older than the
profile's ``max_estimate_age_ms`` (from its joint sample's arrival), when it is not finite, in
``advise`` mode, and in every command of the watchdog. Its size never exceeds the profile's
``max_force_n``. The watchdog (a thread) sends a zero command when no frame has come for one
period of the stream (a stalled estimator, a stopped stream) and every period while that lasts,
and :meth:`Commander.close` sends one on every exit (the end of the stream, SIGINT, SIGTERM, an
error: the live session closes it in a ``finally``). Every command sent is kept for the
recording (:meth:`Commander.take_sent`): ``/live/guidance/command``.
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time
from typing import Any, Iterable

import numpy as np

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.robot import messages
from pipeline.robot.session import Session
from pipeline.safety import Safety

from pipeline.live.zenoh_io import encode_attachment, open_session, publisher_key

MODES = ("advise", "wrench")
# Why a command was sent (the command channel's ``cause`` column).
CAUSES = ("frame", "stale", "stalled", "exit")
FRAME, STALE, STALLED, EXIT = range(len(CAUSES))
FORCE, WAY_BACK = catalogue.GUIDANCE_FORCE.topic, catalogue.GUIDANCE_WAY_BACK.topic
MARGIN, ZONE, TTT = (catalogue.GUIDANCE_MARGIN.topic, catalogue.GUIDANCE_ZONE.topic,
                     catalogue.GUIDANCE_TIME_TO_THRESHOLD.topic)
STRAIN = catalogue.TENDON_STRAIN.topic


def topics(session: Session) -> dict[str, str]:
    """The two topics, under the robot's namespace."""
    ns = f"/{session.robot_name}"
    return {"advise": f"{ns}/strain_guidance", "wrench": f"{ns}/command/wrench"}


class _Publisher:
    """One rmw_zenoh publisher: the exact key of its type and hash, an attachment per put."""

    def __init__(self, zsession: Any, topic: str, ros_type: str, domain: int):
        from mcap_ros2._dynamic import serialize_dynamic

        self.key = publisher_key(topic, ros_type, domain, messages.type_hash(ros_type))
        self.encode = serialize_dynamic(ros_type, messages.joined(ros_type))[ros_type]
        self.publisher = zsession.declare_publisher(self.key)
        self.gid = os.urandom(16)
        self.sequence = 0

    def put(self, message: dict) -> bool:
        """Sent (False: the session is gone; the command is still recorded, and said so)."""
        self.sequence += 1
        try:
            self.publisher.put(self.encode(message), attachment=encode_attachment(self.sequence, time.time_ns(),
                                                                                  self.gid))
        except Exception:  # zenoh.ZError: the session closed under it; nothing else may stop the watchdog
            return False
        return True

    def close(self) -> None:
        try:
            self.publisher.undeclare()
        except Exception:
            pass


class Commander:
    """Live mode's messages to the robot: :meth:`frame` after each frame, the watchdog between
    them, :meth:`close` at the end. ``mode``: ``advise`` or ``wrench``; ``safety``: the patient's
    profile; ``period_s``: the stream's frame period (the watchdog's cycle)."""

    def __init__(self, mode: str, session: Session, safety: Safety, period_s: float | None = None, domain: int = 0,
                 connect: Iterable[str] = (), listen: Iterable[str] = (), zenoh_mode: str = "peer"):
        if mode not in MODES:
            raise PipelineError(f"option --guide {mode}: expected one of off, record, {', '.join(MODES)}")
        self.mode, self.session, self.safety, self.period_s, self.domain = mode, session, safety, period_s, domain
        self.endpoints = (tuple(connect), tuple(listen), zenoh_mode)  # a session of its own (a replay's)
        self.max_age_ns = safety.max_estimate_age_ms * 1e6
        self.topics = topics(session)
        self.R_base_shoulder = session.R_base_shoulder
        self.base_frame = f"{session.robot_name}_link_0"
        self._lock = threading.Lock()  # the frame loop's thread and the watchdog's send in turn
        self._sent: collections.deque = collections.deque()
        self._publishers: dict[str, _Publisher] = {}
        self._zsession: Any = None
        self._own_session = False
        self._last_frame_ns: int | None = None
        self._last_joints: np.ndarray | None = None
        self._last_zero_ns: int | None = None
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._closed = False
        self.unsent = 0  # messages the session did not take (it had closed)

    # -- life cycle ----------------------------------------------------------------------------

    def start(self, zsession: Any = None) -> "Commander":
        """Publish on ``zsession`` (the Zenoh source's), or on a session of its own opened with
        the endpoints given; the watchdog starts."""
        if zsession is None:
            connect, listen, mode = self.endpoints
            zsession, self._own_session = open_session(mode, connect, listen), True
        self._zsession = zsession
        types = {"advise": messages.STRAIN_GUIDANCE, "wrench": messages.LBR_WRENCH_COMMAND}
        wanted = ("advise", "wrench") if self.mode == "wrench" else ("advise",)
        for name in wanted:
            self._publishers[name] = _Publisher(zsession, self.topics[name], types[name], self.domain)
        self._watchdog = threading.Thread(target=self._watch, name="guide-watchdog", daemon=True)
        self._watchdog.start()
        return self

    def close(self) -> None:
        """A zero command (``wrench``), then the publishers and the watchdog stopped. Safe to
        call more than once, and from a ``finally``."""
        if self._closed:
            return
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
        with self._lock:
            try:
                self._zero(EXIT)
            finally:
                self._closed = True
                for p in self._publishers.values():
                    p.close()
                if self._own_session and self._zsession is not None:
                    try:
                        self._zsession.close()
                    except Exception:
                        pass

    # -- per frame -----------------------------------------------------------------------------

    def frame(self, stamp_ns: int, arrival_ns: int, joints: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """The frame's guidance sent (``values``: the frame's rows by catalogue topic, with the
        guidance's; a skipped frame's are NaN), and with ``wrench`` its force as a command."""
        now = time.monotonic_ns()
        age_ns = now - arrival_ns
        force = values.get(FORCE)
        fresh = age_ns <= self.max_age_ns
        f_shoulder = np.zeros(3)
        if fresh and force is not None and bool(np.isfinite(force).all()):
            f_shoulder = _bounded(np.asarray(force, dtype=float), self.safety.max_force_n)
        f_base = self.R_base_shoulder @ f_shoulder
        with self._lock:
            if self._closed:
                return
            self._last_frame_ns, self._last_joints, self._last_zero_ns = now, np.array(joints, dtype=float), None
            commanded = self.mode == "wrench"
            if commanded:
                self._wrench(joints, f_base, FRAME if fresh else STALE, age_ns)
            self._advise(stamp_ns, age_ns, values, f_base, commanded and bool(np.any(f_base)))

    def take_sent(self) -> list[tuple[int, np.ndarray]]:
        """The commands sent since the last call: (monotonic ns, row of the command channel)."""
        out = []
        while self._sent:
            out.append(self._sent.popleft())
        return out

    # -- the watchdog --------------------------------------------------------------------------

    def _watch(self) -> None:
        # Checks twice a period: a zero goes out within one period of the last frame's due time
        # (the period is the stream's, once its rate is known: no frame comes before).
        while not self._stop.wait((self.period_s or 0.01) / 2):
            with self._lock:
                last, period = self._last_frame_ns, self.period_s
                if self._closed or last is None or period is None:
                    continue
                now = time.monotonic_ns()
                again = self._last_zero_ns is None or now - self._last_zero_ns >= period * 1e9
                if now - last > period * 1e9 * 1.5 and again:  # and once a period while it lasts
                    self._zero(STALLED)
                    self._last_zero_ns = now

    # -- the messages (under the lock) ---------------------------------------------------------

    def _zero(self, cause: int) -> None:
        if self.mode == "wrench" and self._last_joints is not None and "wrench" in self._publishers:
            self._wrench(self._last_joints, np.zeros(3), cause, -1)

    def _wrench(self, joints: np.ndarray, f_base: np.ndarray, cause: int, age_ns: int) -> None:
        if cause != FRAME:
            f_base = np.zeros(3)
        _, R_flange = self.session.arm.forward(joints)
        f_flange = R_flange.T @ f_base
        wrench = [float(f_flange[0]), float(f_flange[1]), float(f_flange[2]), 0.0, 0.0, 0.0]
        if not self._publishers["wrench"].put({"joint_position": [float(v) for v in joints], "wrench": wrench}):
            self.unsent += 1
        self._sent.append((time.monotonic_ns(), np.array(
            [*wrench, *f_base, age_ns / 1e6 if age_ns >= 0 else np.nan, float(cause)])))

    def _advise(self, stamp_ns: int, age_ns: int, values: dict, f_base: np.ndarray, commanded: bool) -> None:
        nan8 = [math.nan] * len(catalogue.RC_ELEMENTS)

        def row(topic: str) -> list[float]:
            v = values.get(topic)
            return [float(x) for x in v] if v is not None else nan8

        wb = values.get(WAY_BACK)
        wb = [float(x) for x in wb] if wb is not None else [math.nan] * 6
        zone = values.get(ZONE)
        if not self._publishers["advise"].put({
            "header": {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
                       "frame_id": self.base_frame},
            "estimate_age_ms": age_ns / 1e6,
            "elements": list(catalogue.RC_ELEMENTS),
            "strain_pct": row(STRAIN),
            "threshold_pct": list(self.safety.per_element()),
            "margin_pp": row(MARGIN),
            "zone": bytes(int(z) if np.isfinite(z) else 255 for z in zone) if zone is not None else b"",
            "time_to_threshold_s": row(TTT),
            "way_back_plane_of_elevation_deg": wb[0], "way_back_elevation_deg": wb[1],
            "way_back_distance_deg": wb[2], "way_back_direction_plane_of_elevation": wb[3],
            "way_back_direction_elevation": wb[4], "danger_level": wb[5],
            "restoring_force": {"x": float(f_base[0]), "y": float(f_base[1]), "z": float(f_base[2])},
            "force_commanded": commanded,
        }):
            self.unsent += 1


def _bounded(force: np.ndarray, most: float) -> np.ndarray:
    size = float(np.sqrt(force @ force))
    return force * (most / size) if size > most else force

