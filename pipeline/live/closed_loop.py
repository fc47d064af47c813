"""The closed loop without a patient (``pipeline simulate closed-loop``): a simulated robot with a
simulated patient in its brace (:mod:`pipeline.robot.closed_loop`) publishes what the stack
publishes over Zenoh, live mode runs in the loop through the same interfaces as with a real
robot, and the robot applies what arrives on its command topic with the stack's delay.

The robot is a process of its own (``python -m pipeline.live.closed_loop serve JOB.json``), so
that its 100 Hz cycle and live mode's frame loop do not share an interpreter. It listens on a
local endpoint; live mode connects to it as to a robot (``--source zenoh:connect=...``) and, with
``--guide wrench``, publishes its commands on the same session. It waits for live mode's
subscribers, then runs the episodes one after another, each from its own start pose (0.6 s of
silence between them: live mode restarts its estimators on the gap), and writes when each began
and ended on the robot's clock (ROS time: the stamps), so that the validation can cut the live
recording into episodes (``pipeline validate guidance``).

Each mode runs the same episodes: ``off`` (live mode with ``--guide record``: the guidance is
computed and recorded, nothing is sent; the arm moves as without it), ``advise`` and ``wrench``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.errors import PipelineError
from pipeline.robot import messages
from pipeline.robot.closed_loop import COMMAND_DELAY_CYCLES, Arm, Episode, Patient, episodes as make_episodes
from pipeline.robot.session import Session

MODES = ("off", "advise", "wrench")
GUIDE_OF = {"off": "record", "advise": "advise", "wrench": "wrench"}  # live mode's --guide per mode
GAP_S = 0.6  # silence between episodes: longer than live's max_gap (a restart) and stall_s
RATE_HZ = 100.0  # the stack's default update rate


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- the robot's process ---------------------------------------------------------------------------

def serve(job: dict) -> dict:
    """Run the episodes of ``job`` (see :func:`run_closed_loop`) as the robot; returns the index:
    each episode's first and last stamp (ns, ROS time) and the commands applied."""
    from mcap_ros2._dynamic import generate_dynamic

    from pipeline.live.ros2_messages import Ros2Encoder
    from pipeline.live.zenoh_io import encode_attachment, open_session, publisher_keys, subscription_key
    from pipeline.models import data
    from pipeline.models import model as model_files
    from pipeline.models.shoulder import Glenohumeral

    session = Session.from_dict(job["session"])
    patient = Patient(**job["patient"])
    eps = [Episode(**{**e, "start_deg": tuple(e["start_deg"]), "target_deg": tuple(e["target_deg"])})
           for e in job["episodes"]]
    rate_hz = float(job.get("rate_hz", RATE_HZ))
    gh = Glenohumeral(data.path(model_files.MODEL_NO_LOAD))
    rng = np.random.default_rng(int(job.get("seed", 0)))
    encoder = Ros2Encoder(session=session)
    zs = open_session("peer", (), (job["listen"],))
    keys = publisher_keys(session)
    pubs = {t: zs.declare_publisher(k) for t, k in keys.items()}
    gids = {t: os.urandom(16) for t in keys}  # one publisher GID per topic, as rmw_zenoh gives each
    seqs = dict.fromkeys(keys, 0)
    decode = generate_dynamic(messages.LBR_WRENCH_COMMAND, messages.joined(messages.LBR_WRENCH_COMMAND))[
        messages.LBR_WRENCH_COMMAND]
    received: list[tuple[int, np.ndarray]] = []  # (arrival cycle, wrench flange frame)
    lock = threading.Lock()
    cycle = [0]

    def on_command(sample) -> None:
        try:
            m = decode(sample.payload.to_bytes())
        except Exception:
            return
        with lock:
            received.append((cycle[0], np.array(m.wrench[:3], dtype=float)))

    topic = f"/{session.robot_name}/command/wrench"
    sub = zs.declare_subscriber(subscription_key(topic), on_command)

    def put(t: str, payload: bytes) -> None:
        seqs[t] += 1
        pubs[t].put(payload, attachment=encode_attachment(seqs[t], time.time_ns(), gids[t]))

    from pipeline.live.zenoh_publish import _matched

    deadline = time.monotonic() + float(job.get("wait_s", 180.0))
    while not all(_matched(p) for p in pubs.values()):
        if time.monotonic() > deadline:
            raise PipelineError("closed loop: live mode never subscribed to the robot's topics")
        time.sleep(0.01)
    time.sleep(float(job.get("settle_s", 1.0)))
    index: dict[str, Any] = {"episodes": []}
    period = 1.0 / rate_hz
    stiffness = session.stiffness_n_per_m or 30.0
    q_prev: np.ndarray | None = None
    # The controller's cycles: cycle c is stamped start + c periods (ROS time, as the stack stamps
    # its joint states) and sent then; the gaps between episodes are cycles without messages.
    start_wall_ns, start_mono, c = time.time_ns(), time.monotonic(), 0
    for k, ep in enumerate(eps):
        arm = Arm(gh, patient, stiffness, ep, rate_hz)
        cycles = int(math.ceil(ep.duration_s * rate_hz))
        first_ns = last_ns = 0
        applied = []
        for i in range(cycles):
            with lock:
                cycle[0] += 1
                now_cycle = cycle[0]
                due = [w for c, w in received if c <= now_cycle - COMMAND_DELAY_CYCLES]
                f_flange = due[-1] if due else np.zeros(3)
                del received[:max(len(due) - 1, 0)]
            R_sh = gh.humerus_rotation(np.radians(arm.pose_deg))
            elbow_s = R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus)
            p_fl, R_fl = session.flange_from_humerus(R_sh, elbow_s)
            commanded = session.R_base_shoulder.T @ (R_fl @ f_flange)  # shoulder frame
            arm.step(commanded)
            applied.append(float(np.linalg.norm(commanded)))
            R_sh = gh.humerus_rotation(np.radians(arm.pose_deg))
            elbow_s = R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus)
            p_fl, R_fl = session.flange_from_humerus(R_sh, elbow_s)
            q, ok = (session.arm.inverse(p_fl, R_fl, q_prev) if q_prev is not None
                     else (session.arm.inverse_from_scratch(p_fl, R_fl), True))
            if not ok:
                raise PipelineError(f"closed loop: episode {k}: the robot cannot follow the arm at "
                                    f"{np.round(arm.pose_deg, 1).tolist()} deg")
            q_prev = q
            # What the robot senses: the arm's reaction to the robot's force, at the elbow.
            w_base = -(session.R_base_shoulder @ arm.force_on_arm)
            lever = session.to_base(elbow_s) - p_fl
            tau_base = np.cross(lever, w_base)
            wrench = np.concatenate([R_fl.T @ w_base, R_fl.T @ tau_base]) + rng.normal(scale=0.05, size=6)
            external = session.arm.jacobian(q).T @ np.concatenate([w_base, tau_base])
            q_meas = q + rng.normal(scale=2e-5, size=7)
            stamp = start_wall_ns + int(round(c * period * 1e9))
            first_ns = first_ns or stamp
            last_ns = stamp
            put(session.joint_states_topic, encoder.joint_state(stamp, q_meas))
            put(session.wrench_topic, encoder.wrench(stamp, wrench))
            put(session.state_topic, encoder.state(q_meas, external))
            c += 1
            time.sleep(max(0.0, start_mono + c * period - time.monotonic()))
        index["episodes"].append({**ep.as_dict(), "first_ns": first_ns, "last_ns": last_ns,
                                  "max_applied_n": max(applied) if applied else 0.0})
        q_prev = None
        c += int(round(GAP_S * rate_hz))
        time.sleep(max(0.0, start_mono + c * period - time.monotonic()))
    sub.undeclare()
    for p in pubs.values():
        p.undeclare()
    zs.close()
    return index


# --- the driver ------------------------------------------------------------------------------------

def run_closed_loop(n: int, seed: int, out: Path, modes: tuple[str, ...] = MODES, patient: Patient = Patient(),
                    threshold_pct: float = 1.4, warning_margin_pp: float = 0.2, stiffness_n_per_m: float = 30.0,
                    max_force_n: float = 10.0, progress: Callable[[str], None] | None = None) -> dict:
    """``n`` seeded episodes, each run with every mode of ``modes``, into ``out``: per mode the
    live recording ``MODE.mcap`` and the robot's index ``MODE.episodes.json``; ``closed-loop.json``
    says what was run (episodes, patient, profile, modes)."""
    from pipeline.live.engine import LiveStages
    from pipeline.live.main import run_live

    patient.check()
    if n < 1:
        raise PipelineError(f"option --episodes: {n}, expected at least 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eps = make_episodes(n, seed, patient.max_speed_deg_s)
    session = Session.from_dict({"exercise": "closed-loop", "stiffness_n_per_m": stiffness_n_per_m,
                                 "force_torque_sensor": True,
                                 "safety": {"threshold_pct": threshold_pct, "warning_margin_pp": warning_margin_pp,
                                            "max_force_n": max_force_n}})
    plan = {"episodes": [e.as_dict() for e in eps], "patient": asdict(patient), "seed": seed,
            "threshold_pct": threshold_pct, "warning_margin_pp": warning_margin_pp, "max_force_n": max_force_n,
            "robot_stiffness_n_per_m": stiffness_n_per_m, "modes": list(modes)}
    (out / "closed-loop.json").write_text(json.dumps(plan, indent=2))
    session_dict = {**asdict(session), "safety": session.safety.as_table()}
    for mode in modes:
        if mode not in MODES:
            raise PipelineError(f"closed loop: mode {mode!r}, expected one of {', '.join(MODES)}")
        record = out / f"{mode}.mcap"
        if record.exists():
            raise PipelineError(f"{record}: exists (a closed-loop folder is written once)")
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        job = {"session": session_dict, "patient": asdict(patient), "episodes": plan["episodes"], "listen": endpoint,
               "seed": seed, "rate_hz": RATE_HZ}
        job_file = out / f"{mode}.job.json"
        job_file.write_text(json.dumps(job))
        index_file = out / f"{mode}.episodes.json"
        if progress:
            progress(f"closed loop: {n} episodes with guidance {mode}")
        robot = subprocess.Popen([sys.executable, "-m", __name__, "serve", str(job_file), str(index_file)],
                                 stderr=subprocess.PIPE, text=True)
        total = sum(e.duration_s + GAP_S for e in eps) + 1.0
        try:
            run_live(f"zenoh:connect={endpoint}", session=session, record=record, duration=total + 2.0,
                     stage_params=LiveStages.default(("guidance",)), guide=GUIDE_OF[mode])
            _, err = robot.communicate(timeout=60)
        finally:
            if robot.poll() is None:
                robot.kill()
        if robot.returncode != 0:
            raise PipelineError(f"closed loop: the simulated robot failed ({mode}): "
                                f"{(err or '').strip().splitlines()[-1:] or ['no message']}")
    return plan


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3 or args[0] != "serve":
        print("usage: python -m pipeline.live.closed_loop serve JOB.json INDEX.json", file=sys.stderr)
        return 2
    try:
        index = serve(json.loads(Path(args[1]).read_text()))
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    Path(args[2]).write_text(json.dumps(index, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
