"""The kinematics' and the forces' filters over a session fed window by window, so that their
stages run in windows as the others do, and give what they give on the whole session.

- ``causal`` and ``kalman`` are recurrences: their state is carried from window to window, and
  the result is the whole-session run's, bit for bit.
- ``zero_phase`` is :class:`pipeline.kernels.zero_phase.ZeroPhaseStream`: the forward pass
  carried, the backward pass in blocks of the session, within a proven bound of the
  whole-session filter (checked when the session ends: :meth:`SeriesFilter.check`).

A window's stage asks for the frames its filter needs (:meth:`SeriesFilter.needs`), feeds the
frames it has computed (:meth:`SeriesFilter.feed`, each frame once, in order) and takes the
outputs of its own frames (:meth:`SeriesFilter.take`).

The session's rate (the filter's design, the causal differences' step) is the median step of
its first ``RATE_PREFIX_S`` seconds, which every first window holds whatever its length (the
stages' context is at least that long): the whole session's when it is shorter, as before.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from scipy import signal

from pipeline.errors import PipelineError

from pipeline.kernels.filters import BACKWARD_DIFF
from pipeline.kernels.zero_phase import TOLERANCE, Reach, ZeroPhaseStream, gradient

RATE_PREFIX_S = 20.0
CONTEXT_MARGIN = 1.25  # the context holds this many times the frames the filter needs (dropped samples), plus 1 s


def prefix_step(time_s: np.ndarray) -> float:
    """The median step (s) of the frames in the session's first ``RATE_PREFIX_S`` seconds
    (``time_s``: the first window's frames, from the session's first; at least two)."""
    prefix = time_s[time_s < time_s[0] + RATE_PREFIX_S]
    return float(np.median(np.diff(prefix if len(prefix) >= 2 else time_s[:2])))


def context_s(sos_of: Callable[[float], np.ndarray] | None, rate_hz: float, derivatives: int) -> float:
    """The context (s) a windowed stage asks the runner for: the frames a zero-phase filter of
    design ``sos_of(rate)`` needs after a window (two blocks), and at least ``RATE_PREFIX_S``."""
    if sos_of is None or not rate_hz > 0 or not math.isfinite(rate_hz):
        return RATE_PREFIX_S + 1.0
    try:
        block = Reach(sos_of(rate_hz)).block(rate_hz, derivatives)
    except PipelineError:  # a design the stage refuses: it says so in its first window
        return RATE_PREFIX_S + 1.0
    return max(RATE_PREFIX_S, CONTEXT_MARGIN * (2 * block + 3) / rate_hz) + 1.0


def _odd(pad: int) -> Callable[[np.ndarray, np.ndarray, bool], np.ndarray]:
    """scipy's odd extension of ``pad`` samples (MATLAB filtfilt's)."""
    def extend(x: np.ndarray, t: np.ndarray, at_start: bool) -> np.ndarray:
        return 2 * x[:1] - x[pad:0:-1] if at_start else 2 * x[-1:] - x[-2:-pad - 2:-1]
    return extend


def matlab_padlen(sos: np.ndarray) -> int:
    """:func:`pipeline.kernels.dsp.filtfilt_matlab`'s padding: 3 x the filter's order."""
    return 3 * (2 * len(sos) - int(sos[-1, 2] == 0 and sos[-1, 5] == 0))


class SeriesFilter:
    """One method's low-pass of a session of ``n`` frames and, for ``derivatives`` of 1 or 2,
    its derivatives (central differences for ``zero_phase``, causal backward differences of step
    ``dt`` for ``causal``; ``kalman``'s own, from ``per_sample``).

    ``zero_phase`` is extended at the session's ends by ``extend`` from ``edge`` frames (default:
    MATLAB filtfilt's odd extension); ``uniform``: the session's steps are all equal (which
    :func:`numpy.gradient` would see on the whole)."""

    def __init__(self, method: str, n: int, rate_hz: float, derivatives: int, sos: np.ndarray | None = None,
                 per_sample: Callable[[np.ndarray], tuple[np.ndarray, ...]] | None = None, dt: float = 0.0,
                 extend: Callable[[np.ndarray, np.ndarray, bool], np.ndarray] | None = None, edge: int = 0,
                 uniform: bool = False):
        self.method, self.n, self.derivatives, self.sos = method, n, derivatives, sos
        self.per_sample, self.dt, self.uniform = per_sample, dt, uniform
        self.fed = 0
        self.reach: Reach | None = None
        self.zero_phase: ZeroPhaseStream | None = None
        if method == "zero_phase":
            assert sos is not None
            self.reach = Reach(sos)
            pad = matlab_padlen(sos)
            self.zero_phase = ZeroPhaseStream(sos, n, self.reach.block(rate_hz, derivatives), edge or pad + 1,
                                              extend or _odd(pad), margin=derivatives)
        self._zi: np.ndarray | None = None
        self._hist: list[np.ndarray] = []  # causal differences: the last two values of each order
        self._out: list[list[np.ndarray]] = []  # outputs of frames [out_start, fed), per order
        self.out_start = 0
        self._t: np.ndarray = np.zeros(0)  # zero_phase: times of frames [t_start, fed)
        self._t_start = 0
        self._first: tuple[np.ndarray, np.ndarray] | None = None  # frames waiting for the start extension

    @property
    def block(self) -> int:
        return self.zero_phase.block if self.zero_phase is not None else 1

    def needs(self, b: int) -> int:
        """How many of the session's frames must have been fed before frames ``[.., b)`` can be taken."""
        return self.zero_phase.needs(b) if self.zero_phase is not None else b

    def feed(self, x: np.ndarray, t: np.ndarray) -> None:
        """The session's next frames (values along axis 0, times in s), each once, in order."""
        if not len(x):
            return
        zp = self.zero_phase
        if zp is not None and zp.zf is None:
            # Its start extension is made of the session's first frames: wait for enough of them.
            if self._first is not None:
                x, t = np.concatenate([self._first[0], x]), np.concatenate([self._first[1], t])
                self._first = None
            if len(x) < min(zp.n, zp.edge):
                self._first = (x, t)
                return
        if zp is not None:
            zp.feed(x, t)
            self._t = np.concatenate([self._t, t]) if len(self._t) else np.asarray(t, dtype=float)
        else:
            self._out.append(self._recur(x))
        self.fed += len(x)

    def _recur(self, x: np.ndarray) -> list[np.ndarray]:
        if self.method == "kalman":
            assert self.per_sample is not None
            rows = [self.per_sample(row) for row in x]
            return [np.array([r[i] for r in rows]) for i in range(1 + self.derivatives)]
        if self.method == "causal":
            assert self.sos is not None
            if self._zi is None:  # started in the steady state of the session's first sample
                self._zi = signal.sosfilt_zi(self.sos)[:, :, None] * x[0][None, None, :]
            q, self._zi = signal.sosfilt(self.sos, x, axis=0, zi=self._zi)
            out = [q]
            for order in range(self.derivatives):
                out.append(self._difference(out[-1], order))
            return out
        return [x]  # no filter

    def _difference(self, x: np.ndarray, order: int) -> np.ndarray:
        """:func:`pipeline.kernels.filters.differentiate` (causal) of frames ``[fed, fed + len(x))``,
        continued from the two frames before them."""
        if len(self._hist) <= order:
            self._hist.append(x[:0])
        both = np.concatenate([self._hist[order], x])
        y = np.empty_like(both)
        y[2:] = (BACKWARD_DIFF[0] * both[2:] + BACKWARD_DIFF[1] * both[1:-1] + BACKWARD_DIFF[2] * both[:-2]) / self.dt
        if self.fed == len(self._hist[order]):  # ``both`` starts at the session's first frame
            y[0] = 0.0  # nothing is known of the past: start at rest
            if len(both) > 1:
                y[1] = (both[1] - both[0]) / self.dt
        self._hist[order] = both[-2:]
        return y[len(both) - len(x):]

    def take(self, a: int, b: int) -> list[np.ndarray]:
        """The outputs (the low-pass, then each derivative) of frames ``[a, b)``; earlier frames
        are forgotten."""
        if self.zero_phase is not None:
            return self._take_zero_phase(a, b)
        out = [np.concatenate(parts) for parts in zip(*self._out)] if self._out else []
        got = [o[a - self.out_start:b - self.out_start] for o in out]
        self._out = [[o[b - self.out_start:] for o in out]] if out else []
        self.out_start = b
        return got

    def _take_zero_phase(self, a: int, b: int) -> list[np.ndarray]:
        zp = self.zero_phase
        assert zp is not None
        parts: list[list[np.ndarray]] = [[] for _ in range(1 + self.derivatives)]
        uniform = self.uniform and zp.n <= 2 * zp.block  # a session run whole by every block
        for lo, z, k0, k1 in zp.runs(a, b):
            t = self._t[lo - self._t_start:lo - self._t_start + len(z)]
            series = [z]
            for _ in range(self.derivatives):
                series.append(gradient(series[-1], t, uniform))
            for i, s in enumerate(series):
                parts[i].append(s[k0 - lo:k1 - lo])
        zp.forget(b)
        keep = max(b - self.derivatives, 0)
        if keep > self._t_start:
            self._t = self._t[keep - self._t_start:]
            self._t_start = keep
        return [np.concatenate(p) for p in parts]

    def check(self, where: str) -> None:
        """Raise when the session's zero-phase bound (its data's own: largest value, closest
        frames) is not under ``TOLERANCE``; call once the session's last frame is taken."""
        if self.zero_phase is None or self.reach is None:
            return
        bound = self.zero_phase.bound(self.reach, self.derivatives)
        if not bound < TOLERANCE:
            raise PipelineError(f"{where}: the windowed zero-phase filter's error bound {bound:.2g} is not under "
                                f"{TOLERANCE:g} (values up to {self.zero_phase.x_max:.3g}, frames "
                                f"{self.zero_phase.h_min:.3g} s apart): not data its windows are sized for")
