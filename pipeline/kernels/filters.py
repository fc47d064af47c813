"""The Butterworth low-pass and the differentiators the kinematics and the forces share, whole
series (offline) and one sample at a time (live mode), with the same recurrences and start.

- ``zero_phase``: forward and backward (:func:`pipeline.kernels.dsp.filtfilt_matlab`, as the published
  pipeline filtered), the magnitude response squared and no delay; central differences.
- ``causal``: forward only, started in the steady state of the first sample; a three-point
  backward difference (exact for quadratics). Its group delay is :func:`group_delay_s`.

:class:`CausalLowpass` and :class:`CausalFilter` are ``causal`` one sample at a time: a stream
fed to them gives, sample for sample, what :func:`lowpass` and :func:`differentiate` give on the
whole series, so live mode and the offline stages compute the same numbers.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from pipeline.kernels.dsp import filtfilt_matlab
from pipeline.errors import PipelineError

# Causal three-point backward difference: exact for quadratics, (3 x_k - 4 x_{k-1} + x_{k-2}) / 2 dt.
BACKWARD_DIFF = np.array([1.5, -2.0, 0.5])


def butter_sos(order: int, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Second-order sections of a Butterworth low-pass.

    ``rate_hz`` is measured from the stamps (1 / median step), so 100 Hz data may say
    100.000000000002 Hz: the Nyquist check allows for that rounding, else a cutoff of exactly
    half the rate would pass and make a filter with its pole on the unit circle."""
    nyquist = rate_hz / 2
    if not 0 < cutoff_hz < nyquist * (1 - 1e-9):
        raise PipelineError(f"stage kinematics: cutoff_hz={cutoff_hz} must lie in (0, {nyquist:.6g}) Hz for "
                            f"{rate_hz:.6g} Hz data (--set kinematics.cutoff_hz)")
    if order < 1:
        raise PipelineError(f"stage kinematics: filter_order={order} must be at least 1")
    return signal.butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos")


def lowpass(x: np.ndarray, sos: np.ndarray, method: str) -> np.ndarray:
    """Filter along axis 0. Zero phase: forward and backward (the magnitude response squared).
    Causal: forward only, started in the steady state of the first sample."""
    if method == "zero_phase":
        return filtfilt_matlab(sos, x, axis=0)  # as the published pipeline (MATLAB's filtfilt)
    if method == "causal":
        zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
        y, _ = signal.sosfilt(sos, x, axis=0, zi=zi)
        return y
    raise PipelineError(f"stage kinematics: unknown method {method!r} (zero_phase or causal)")


def differentiate(x: np.ndarray, time_s: np.ndarray, method: str) -> np.ndarray:
    """d/dt along axis 0: central differences (zero phase) or causal backward differences."""
    if method == "zero_phase":
        return np.gradient(x, time_s, axis=0, edge_order=1)
    dt = float(np.median(np.diff(time_s)))
    y = np.empty_like(x)
    y[2:] = (BACKWARD_DIFF[0] * x[2:] + BACKWARD_DIFF[1] * x[1:-1] + BACKWARD_DIFF[2] * x[:-2]) / dt
    y[1] = (x[1] - x[0]) / dt
    y[0] = 0.0  # nothing is known of the past: start at rest
    return y


def group_delay_s(sos: np.ndarray, rate_hz: float, method: str, derivatives: int = 0, at_hz: float = 1.0) -> float:
    """Group delay (s) at ``at_hz`` of the filter followed by ``derivatives`` differentiators."""
    if method == "zero_phase":
        return 0.0
    w = 2 * np.pi * at_hz / rate_hz
    b, a = signal.sos2tf(sos)
    _, gd = signal.group_delay((b, a), w=[w])
    total = float(gd[0])
    if derivatives:
        # The differentiator's zero at z = 1 only adds +90 deg of phase; its delay is that of
        # the rest of its response.
        _, h = signal.freqz(BACKWARD_DIFF, worN=[w - 1e-6, w + 1e-6])
        phase = np.unwrap(np.angle(h))
        total += derivatives * float(-(phase[1] - phase[0]) / 2e-6)
    return total / rate_hz


class CausalLowpass:
    """``lowpass(method="causal")`` one sample at a time: the same recurrence and start."""

    def __init__(self, sos: np.ndarray):
        self.sos = sos
        self._zi0 = signal.sosfilt_zi(sos)[:, :, None]
        self.zi: np.ndarray | None = None

    def reset(self) -> None:
        self.zi = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.zi is None:
            self.zi = self._zi0 * x[None, None, :]
        y, self.zi = signal.sosfilt(self.sos, x[None, :], axis=0, zi=self.zi)
        return y[0]


class CausalFilter:
    """``lowpass(method="causal")`` then ``differentiate(method="causal")`` twice, one sample at
    a time (live mode's; the same recurrences and start as the whole-series functions, so a
    stream gives what the stage gives on the whole recording)."""

    def __init__(self, sos: np.ndarray, rate_hz: float, n: int):
        self.sos, self.dt, self.n = sos, 1.0 / rate_hz, n
        self.low = CausalLowpass(sos)
        self.reset()

    @property
    def zi(self) -> np.ndarray | None:
        return self.low.zi

    def reset(self) -> None:
        self.low.reset()
        self.count = 0
        self.q_hist = np.zeros((2, self.n))  # q_{k-1}, q_{k-2}
        self.qd_hist = np.zeros((2, self.n))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = self.low(x)
        qd = self._derivative(q, self.q_hist)
        qdd = self._derivative(qd, self.qd_hist)
        self.count += 1
        return q, qd, qdd

    def predict_next(self, x: np.ndarray, x_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) expected at the next sample: the filter's output for the raw samples' linear
        extrapolation (it depends on the newest sample only through its small feed-through)."""
        return self.predict(2.0 * x - x_prev)

    def group_delay_s(self, at_hz: float = 1.0) -> float:
        return group_delay_s(self.sos, 1.0 / self.dt, "causal", 0, at_hz)

    def describe(self) -> str:
        return f"butterworth causal: group delay at 1 Hz {self.group_delay_s() * 1e3:.1f} ms"

    def predict(self, x_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) the next call would return for the raw sample ``x_next``, without changing
        the state (live mode builds the next frame's matrices from it ahead of time)."""
        if self.zi is None or self.count < 2:
            raise ValueError("no prediction before the third sample")
        y, _ = signal.sosfilt(self.sos, x_next[None, :], axis=0, zi=self.zi)
        q = y[0]
        qd = (BACKWARD_DIFF[0] * q + BACKWARD_DIFF[1] * self.q_hist[0] + BACKWARD_DIFF[2] * self.q_hist[1]) / self.dt
        return q, qd

    def _derivative(self, x: np.ndarray, hist: np.ndarray) -> np.ndarray:
        k = self.count
        if k == 0:
            d = np.zeros(self.n)
        elif k == 1:
            d = (x - hist[0]) / self.dt
        else:
            d = (BACKWARD_DIFF[0] * x + BACKWARD_DIFF[1] * hist[0] + BACKWARD_DIFF[2] * hist[1]) / self.dt
        hist[1] = hist[0]
        hist[0] = x
        return d
