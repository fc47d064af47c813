"""Stage ``forces``: the robot's measured wrench as the wrench on the arm in the elbow frame.

The maths is :mod:`pipeline.kernels.forces` (the source's choice, the dead-band's signature, the
frames' alignment, the elbow wrench, the filters), which live mode runs too; this adapter reads
the robot's channels, calls the kernels and builds the output channel, on the joint angles'
clock (the kinematics' frames). The channel says which source it used (``source``, and why) and
what the wrench topic looks like (``wrench_topic``); when the wrench topic is used and shows the
driver's dead-band, the stage warns.

The RMR stage applies it to the model's humerus at the elbow every frame (the force along the
humerus and the other two torques are carried by the joints, as in the thesis). Applies to robot
recordings only.

It runs in windows of the joint angles' frames, as the later stages do: each frame's wrench is
computed once (the window's context holds the samples its hold needs and the frames its
zero-phase filter needs after it, :class:`pipeline.kernels.streams.SeriesFilter`), and the
dead-band's signature is tallied over the session (said in the last window's attributes).
"""

from __future__ import annotations

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import OptionError, PipelineError, parameters_of
from pipeline.kernels import forces as kernel
from pipeline.robot.session import Session
from pipeline.kernels import streams
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext, Windows

Params = kernel.Params  # the stage's parameters (cli, bench and validate take them from here)

# The channels, as the catalogue names them (validate takes the topics from here).
JOINTS = catalogue.JOINT_POSITION.topic
WRENCH = catalogue.WRENCH.topic
TORQUE = catalogue.EXTERNAL_TORQUE.topic
ELBOW_WRENCH = catalogue.ELBOW_WRENCH.topic


def _wrench_topic(ctx: StageContext, signature: str, use: str, why: str, last: bool) -> tuple[str, list[str]]:
    """What the wrench topic looks like (for the channel's attributes), and the warning when the
    stage uses it and it is the driver's estimate (said once, when the session's last window
    has shown the whole topic)."""
    if WRENCH not in ctx.channels:
        return "absent", []
    if not (signature and use == "wrench"):
        return (f"{kernel.ESTIMATE}: {signature}" if signature else "no dead-band seen"), []
    w_ch = ctx.channels[WRENCH]
    text = (f"source wrench topic {w_ch.attrs.get('source_topic', WRENCH)} ({why}), which looks like the "
            f"driver's estimate, not a sensor ({signature}): forces within its dead-band of 2 N are cut "
            f"(--set forces.source=torque uses the external joint torques)")
    if last:
        ctx.warn(text)
    return f"{kernel.ESTIMATE}: {signature}", [text]


CLOCK_SLACK_S = 0.25


class _Session:
    """What the stage keeps from one window of a session to the next: the source's choice, the
    filter, the frames computed ahead of the window (its context), and what the wrench topic
    has shown so far (its dead-band's signature)."""

    def __init__(self, ctx: StageContext, p: Params, joints: Channel):
        self.session = session = Session.from_metadata(ctx.meta)
        kernel.check_method(p)
        self.use, self.why = kernel.choose_source(p.source, session, WRENCH in ctx.channels, TORQUE in ctx.channels)
        self.topic = WRENCH if self.use == "wrench" else TORQUE
        if self.topic not in ctx.channels:
            raise PipelineError(f"stage forces with source={self.use} needs channel {self.topic}, which the recording lacks")
        frames, samples = ctx.extent(JOINTS), ctx.extent(self.topic)
        period = streams.prefix_step(joints.time) if len(joints) > 1 else 0.0
        # Samples beyond the frames are harmless (each frame holds the latest one at or before it),
        # but far beyond them the two clocks are not one: a stream stamped on arrival overruns by a
        # few periods when its publisher falls behind; misaligned clocks are off by seconds.
        slack = max(1.5 * period, CLOCK_SLACK_S)
        if samples.start_ns is not None and samples.end_ns is not None and frames.start_ns is not None \
                and frames.end_ns is not None:
            first, last = samples.start_ns / 1e9, samples.end_ns / 1e9
            j_first, j_last = frames.start_ns / 1e9, frames.end_ns / 1e9
            if first < j_first - slack or last > j_last + slack:
                raise PipelineError(f"channel {self.topic}: {first:.3f}..{last:.3f} s reaches beyond the joint angles' "
                                    f"{j_first:.3f}..{j_last:.3f} s (clocks not aligned?)")
        self.first_sample_ns = samples.start_ns
        self.rate = float(joints.attrs.get("sample_rate_hz") or 0.0) or (1.0 / period)
        self.n = frames.count
        self.filter, self.filtered = kernel.series_filter(p, session, self.n, self.rate)
        self.tally = kernel.SignatureTally() if WRENCH in ctx.channels else None
        self.emitted = self.computed = 0

    def _compute(self, ctx: StageContext, joints: Channel, rows: slice) -> None:
        """The elbow wrench of joints' frames ``rows`` (the session's next), fed to the filter."""
        source = ctx.channels[self.topic]
        values = source.values[:, [source.names.index(n) for n in kernel.WRENCH_NAMES]] if self.use == "wrench" \
            else source.values
        t_ns = joints.log_time_ns[rows]
        if len(t_ns) and len(source) and source.log_time_ns[0] > t_ns[0] \
                and source.log_time_ns[0] != self.first_sample_ns:
            raise PipelineError(f"channel {self.topic}: no sample at or before the frame at {t_ns[0] / 1e9:.3f} s within "
                                f"the window's context (a gap longer than the forces' windows reach); run it in one "
                                f"window (--window-s longer than the session)")
        # One rule for offline and live: each frame takes the latest sample at or before its stamp.
        measured = kernel.align_wrench(t_ns, source.log_time_ns, values)
        q = joints.values[rows]
        out = np.empty((len(q), 3))
        for i in range(len(q)):
            out[i] = kernel.elbow_wrench(self.session, q[i], measured[i], self.use)
            if i % 500 == 0:
                ctx.progress(i + 1, len(q))
        self.filter.feed(out, joints.time[rows])
        self.computed += len(q)

    def window(self, ctx: StageContext, joints: Channel, last: bool) -> dict[str, Channel]:
        own = ctx.own(JOINTS)
        a, b = self.emitted, self.emitted + len(own)
        w = ctx.window
        if len(own):
            left = int(np.searchsorted(joints.log_time_ns, own.log_time_ns[0]))
        else:
            left = 0 if w is None or w.first else int(np.searchsorted(joints.log_time_ns, w.start_ns))
        base = a - left  # the session's index of the window's first joints frame
        if self.computed < base + len(joints):
            self._compute(ctx, joints, slice(self.computed - base, len(joints)))
        if self.filter.fed < self.filter.needs(b):
            raise PipelineError(f"channel {JOINTS}: the window ending at frame {b} has frames up to {self.filter.fed}, "
                                f"the forces' filter needs {self.filter.needs(b)}; run it in one window (--window-s "
                                f"longer than the session)")
        out = self.filter.take(a, b)[0] if b > a else np.zeros((0, 3))
        self.emitted = b
        if self.tally is not None:
            w_ch = ctx.own(WRENCH)
            self.tally.add(w_ch.values[:, [w_ch.names.index(n) for n in kernel.WRENCH_NAMES]])
        if last:
            self.filter.check(f"channel {ELBOW_WRENCH}")
        signature = self.tally.signature() if self.tally is not None else ""
        wrench_topic, warnings = _wrench_topic(ctx, signature, self.use, self.why, last)
        attrs = {"sample_rate_hz": f"{self.rate:g}", "frame": "elbow", "source": self.use, "source_why": self.why,
                 "wrench_topic": wrench_topic, "filter": self.filtered,
                 "description": "wrench of the robot on the arm, elbow frame (x_el towards the GH centre)"}
        if warnings:
            attrs["warnings"] = json.dumps(warnings)
        return {ELBOW_WRENCH: catalogue.ELBOW_WRENCH.channel(own.log_time_ns, out, attrs)}


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    joints = ctx.channels[JOINTS]
    # A whole run (no window) keeps nothing: the context may be used again.
    session = ctx.state.get("session") if ctx.window is not None else None
    if session is None:  # the session's first window, or the whole session
        session = _Session(ctx, p, joints)
        if ctx.window is not None:
            ctx.state["session"] = session
    return session.window(ctx, joints, ctx.window is None or ctx.window.last)


# --- live: the latest force sample of each frame ---------------------------------------------------

def _live_needs(p: Params) -> None:
    if p.method not in ("kalman", "causal"):
        raise OptionError.setting("forces.method", "live mode filters the elbow wrench causally (kalman or causal)",
                                  p.method)


class LiveForces(Step):
    """The frame's elbow wrench from the latest sample of the source the stage would choose
    (:func:`~pipeline.kernels.forces.choose_source`, :func:`~pipeline.kernels.forces.elbow_wrench`
    at the flange pose the kinematics found), filtered causally by ``method``
    (:func:`~pipeline.kernels.forces.live_filter`); zero without a sample."""

    phases = ("forces",)

    def __init__(self, ctx: LiveContext, p: Params):
        self.p = p
        self.session = Session.from_metadata(ctx.meta)
        self.filter: kernel.KalmanLowpass | kernel.CausalLowpass | None = None
        self.zero = np.zeros(len(catalogue.ELBOW_WRENCH_NAMES))
        self.present(frozenset((WRENCH, TORQUE)))

    def present(self, topics: frozenset[str]) -> None:
        with parameters_of("forces"):
            self.source, self.why = kernel.choose_source(self.p.source, self.session, WRENCH in topics, TORQUE in topics)

    def design(self, rate_hz: float) -> None:
        with parameters_of("forces"):
            self.filter = kernel.live_filter(self.p, self.session, rate_hz)

    def __call__(self, frame: LiveFrame) -> None:
        measured = frame.wrench if self.source == "wrench" else frame.torque
        if measured is None:
            frame.values[ELBOW_WRENCH] = self.zero
        else:
            elbow = kernel.elbow_wrench(self.session, frame.joints, measured, self.source, frame.scratch.get("flange"))
            frame.values[ELBOW_WRENCH] = self.filter(elbow) if self.filter is not None else elbow
        frame.mark()

    def restart(self) -> None:
        if self.filter is not None:
            self.filter.reset()

    forget = restart

    def provenance(self) -> dict:
        return {"forces_source": self.source}


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    return [LiveChannel(catalogue.ELBOW_WRENCH, {"sample_rate_hz": f"{rate_hz:g}", "frame": "elbow"})]


STAGE = Stage(
    name="forces",
    reads=(JOINTS,),
    optional_reads=(WRENCH, TORQUE),
    writes=(ELBOW_WRENCH,),
    applies_when=(WRENCH, TORQUE),
    params=Params(),
    version="3",
    run=run,
    description="robot sessions: the measured wrench as force_y, force_z, torque_x on the arm in the elbow frame",
    # Frames on their own but for the filter, whose zero-phase pass needs the frames after a
    # window (the context), and the hold, the sample before a window's first frame.
    windows=Windows(seconds=60.0, context_s=kernel.context_s),
    live=Live(build=LiveForces, channels=_live_channels, defaults=(("method", "kalman"),), needs=_live_needs,
              every_frame=True),
)
