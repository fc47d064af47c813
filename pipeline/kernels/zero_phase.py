"""A zero-phase (forward-backward) filter over a session fed window by window, within a proven
bound of the whole-session filter (``scipy.signal.sosfiltfilt`` with the same end extensions).

The forward pass is causal: its state is carried from one window to the next, so it is the whole
session's forward pass, bit for bit. The backward pass needs the whole future; a window cannot
have it, so the session's frames are cut into blocks of ``block`` frames (counted from the
session's first frame, not from any window), and block j's outputs come from a backward pass
started at frame ``S = min((j + 2) * block, n)``: at the session's end (with its end extension,
exactly as the whole-session filter) or from the steady state of the forward output there. A
frame's value therefore depends on its block and the data, never on where the windows fall, and
a window needs ``2 * block`` frames (plus ``margin``) after it.

Why that is within the bound (:class:`Reach`): started from the steady state ``zi0 * y[S-1]``
rather than the true backward state, the backward pass's state is off by some ``e``, which then
decays as ``A^d`` (``A`` the state matrix of the cascaded sections as :func:`scipy.signal.sosfilt`
keeps them); at a frame ``d`` samples before ``S - 1`` its output is off by ``C A^d e``. In
deviation form the true state is the backward filter's response to ``y`` less ``y[S-1]``, so
``|e| <= G W`` with ``G = sup_K |A^K zi0| + sum_j |A^j B|`` and ``W = max |y - y[S-1]| <=
2 h1 X``, ``h1`` the impulse response's l1 norm and ``X`` the largest |input| (the end extensions
included). Central differences (:func:`gradient`) add at most ``2 / h_min`` per derivative times
the difference ``C A^d (A - I) e`` of neighbouring errors (their weights sum to 0). Every norm is
computed for the filter, their suprema over ``d`` with the tail bound ``|A^k| <= 1``, so the bound
is the filter's own, not an estimate.
"""

from __future__ import annotations

from typing import Callable, Iterator

import numpy as np
from scipy import signal

from pipeline.errors import PipelineError

# Blocks are sized for inputs up to this size (rad, m, N, N m) and frames a quarter of a
# period apart; the session's own bound is checked against TOLERANCE when it ends.
ASSUMED_MAX = 1e4
ASSUMED_SPACING = 0.25
TOLERANCE = 1e-9
DESIGN_MARGIN = 10.0  # blocks sized for TOLERANCE / DESIGN_MARGIN

# (first, last) frames' values and times -> the extension filtered before the first frame
# (at_start) or after the last, in filtering order.
Extend = Callable[[np.ndarray, np.ndarray, bool], np.ndarray]


def _state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the cascade in the state coordinates sosfilt keeps (its ``zi``), read off
    sosfilt itself: one step from each unit state, and from rest with a unit input."""
    k = 2 * len(sos)

    def step(zi: np.ndarray, x: float) -> tuple[float, np.ndarray]:
        y, zf = signal.sosfilt(sos, np.array([x]), zi=zi.reshape(len(sos), 2))
        return float(y[0]), zf.reshape(-1)

    A, C = np.zeros((k, k)), np.zeros(k)
    for i in range(k):
        C[i], A[:, i] = step(np.eye(k)[i], 0.0)
    _, B = step(np.zeros(k), 1.0)
    return A, B, C


class Reach:
    """The bound on the blocked backward pass's error for one filter (see the module)."""

    def __init__(self, sos: np.ndarray):
        A, B, C = _state_space(sos)
        zi0 = signal.sosfilt_zi(sos).reshape(-1)
        # A stride k with |A^k| <= 1/2: any k consecutive terms of A^d v bound all later ones,
        # and the tail of a sum beyond them is at most twice theirs.
        k, power = 1, A.copy()
        while np.linalg.norm(power, 2) > 0.5:
            if k > 1 << 26:
                raise PipelineError("zero-phase filter: its state does not decay (poles on the unit circle)")
            power, k = power @ power, 2 * k
        rows, cols = [C, C @ (A - np.eye(len(A)))], [B, zi0]
        norms: list[list[float]] = [[], [], [], []]  # |C A^d|, |C A^d (A - I)|, |A^d B|, |A^d zi0|
        while True:
            for i, v in enumerate(rows + cols):
                norms[i].append(float(np.linalg.norm(v)))
            rows = [r @ A for r in rows]
            cols = [A @ c for c in cols]
            n = len(norms[0])
            if n >= 2 * k and max(norms[0][-k:]) < 1e-32 * max(norms[0]):
                break
        seqs = [np.asarray(seq) for seq in norms]
        # sup over d' >= d: the largest term from d on (the last k bound every later one)
        self._sup = [np.maximum.accumulate(seq[::-1])[::-1] for seq in seqs[:2]]
        self.gain = float(seqs[3].max() + seqs[2].sum() + 2 * seqs[2][-k:].sum())  # G
        h = signal.sosfilt(sos, np.r_[1.0, np.zeros(n - 1)])
        self.h1 = float(np.abs(h).sum() + 2 * k * np.linalg.norm(B) * self._sup[0][-k])  # |h|_1, tail included

    def _p(self, which: int, d: int) -> float:
        seq = self._sup[which]
        return float(seq[min(max(d, 0), len(seq) - 1)])

    def bound(self, d: int, x_max: float, h_min: float, derivatives: int) -> float:
        """Largest error of the ``derivatives``-th difference of the output at frames ``d`` or
        more samples before a backward pass's start, for inputs up to ``x_max`` and frames at
        least ``h_min`` apart."""
        error = self.gain * 2 * self.h1 * x_max
        if derivatives == 0:
            return self._p(0, d) * error
        return (2 / h_min) ** derivatives * 2 ** (derivatives - 1) * self._p(1, d - derivatives) * error

    def block(self, rate_hz: float, derivatives: int) -> int:
        """The block length (frames) that keeps :meth:`bound` under ``TOLERANCE / DESIGN_MARGIN``
        for inputs up to ``ASSUMED_MAX`` at frames ``ASSUMED_SPACING`` of a period apart."""
        h = ASSUMED_SPACING / rate_hz
        target = TOLERANCE / DESIGN_MARGIN
        d = next((d for d in range(len(self._sup[0])) if self.bound(d, ASSUMED_MAX, h, derivatives) <= target), None)
        if d is None:
            raise PipelineError("zero-phase filter: its response does not decay enough to run in windows")
        return max(d, 3)


def gradient(f: np.ndarray, t: np.ndarray, uniform: bool) -> np.ndarray:
    """``np.gradient(f, t, axis=0, edge_order=1)`` on a run of a session's frames, its formula
    chosen by the session (``uniform``: every step of the session equal), not by the run: on a
    uniform run of a session that is not, numpy would take the uniform formula."""
    if uniform or len(f) < 2:
        return np.gradient(f, t, axis=0, edge_order=1) if len(f) >= 2 else np.zeros_like(f)
    out = np.empty_like(f)
    dx = np.diff(t)
    shape = (-1,) + (1,) * (f.ndim - 1)  # steps along axis 0, broadcast over the values
    dx1, dx2 = dx[:-1].reshape(shape), dx[1:].reshape(shape)
    a = -(dx2) / (dx1 * (dx1 + dx2))
    b = (dx2 - dx1) / (dx1 * dx2)
    c = dx1 / (dx2 * (dx1 + dx2))
    out[1:-1] = a * f[:-2] + b * f[1:-1] + c * f[2:]
    out[0] = (f[1] - f[0]) / dx[0]
    out[-1] = (f[-1] - f[-2]) / dx[-1]
    return out


class ZeroPhaseStream:
    """The zero-phase filter of a session of ``n`` frames, fed its frames in order, window by
    window (:meth:`feed`), and asked for blocks' outputs (:meth:`runs`). ``edge`` frames at each
    end make its extensions (``extend``); ``margin``: frames before a block its caller also
    needs from the same backward pass (2 for two central differences)."""

    def __init__(self, sos: np.ndarray, n: int, block: int, edge: int, extend: Extend, margin: int = 0):
        self.sos, self.n, self.block, self.edge, self.extend, self.margin = sos, n, block, edge, extend, margin
        self.zi0 = signal.sosfilt_zi(sos)[:, :, None]
        self.zf: np.ndarray | None = None  # the forward state before frame ``fed``
        self.fed = 0
        self.y_start = 0  # frame index of self.y[0]
        self.y: np.ndarray | None = None
        self.tail_x: np.ndarray | None = None  # the last ``edge`` frames fed (the end extension's)
        self.tail_t: np.ndarray | None = None
        self.x_max = 0.0
        self.h_min = np.inf
        self.interior = False  # a backward pass started before the session's end

    def feed(self, x: np.ndarray, t: np.ndarray) -> None:
        """The next frames (values along axis 0, their times), final: the forward pass goes over them."""
        if not len(x):
            return
        if self.zf is None:
            if len(x) < min(self.n, self.edge):
                raise PipelineError(f"zero-phase filter: {len(x)} frames to start from, its extension needs {self.edge}")
            ext = self.extend(x[:self.edge], t[:self.edge], True)
            self._note(ext, None)
            _, self.zf = signal.sosfilt(self.sos, ext, axis=0, zi=self.zi0 * ext[:1])
        y, self.zf = signal.sosfilt(self.sos, x, axis=0, zi=self.zf)
        self._note(x, t if self.tail_t is None else np.r_[self.tail_t[-1:], t])
        self.y = y if self.y is None else np.concatenate([self.y, y])
        self.tail_x = x[-self.edge:] if self.tail_x is None else np.concatenate([self.tail_x, x])[-self.edge:]
        self.tail_t = t[-self.edge:] if self.tail_t is None else np.concatenate([self.tail_t, t])[-self.edge:]
        self.fed += len(x)

    def _note(self, x: np.ndarray, t: np.ndarray | None) -> None:
        if x.size:
            self.x_max = max(self.x_max, float(np.max(np.abs(x))))
        if t is not None and len(t) > 1:
            self.h_min = min(self.h_min, float(np.min(np.diff(t))))

    def needs(self, b: int) -> int:
        """The frames that must have been fed to give the outputs of frames before ``b``."""
        if b <= 0:
            return 0
        return min((((b - 1) // self.block) + 2) * self.block, self.n)

    def runs(self, a: int, b: int) -> Iterator[tuple[int, np.ndarray, int, int]]:
        """For each block with frames in ``[a, b)``: (lo, z, k0, k1): the backward pass's output
        ``z`` of frames ``[lo, lo + len(z))``, of which frames ``[k0, k1)`` are the block's in
        ``[a, b)`` (``lo = k0 - margin``, or 0)."""
        assert self.y is not None and self.zf is not None
        for j in range(a // self.block, (b - 1) // self.block + 1):
            k0, k1 = max(a, j * self.block), min(b, (j + 1) * self.block)
            S = min((j + 2) * self.block, self.n)
            lo = max(k0 - self.margin, 0)
            if lo < self.y_start or S > self.fed:
                raise PipelineError(f"zero-phase filter: frames {lo}..{S} needed, {self.y_start}..{self.fed} at hand")
            y = self.y[lo - self.y_start:S - self.y_start]
            if S == self.n:  # the session's end: its extension, as the whole-session filter
                assert self.tail_x is not None and self.tail_t is not None
                ext = self.extend(self.tail_x, self.tail_t, False)
                self._note(ext, None)
                y_end, _ = signal.sosfilt(self.sos, ext, axis=0, zi=self.zf)
                back = np.concatenate([y_end[::-1], y[::-1]])
                z, _ = signal.sosfilt(self.sos, back, axis=0, zi=self.zi0 * back[:1])
                z = z[len(ext):][::-1]
            else:
                self.interior = True
                z, _ = signal.sosfilt(self.sos, y[::-1], axis=0, zi=self.zi0 * y[-1:])
                z = z[::-1]
            yield lo, z, k0, k1

    def forget(self, before: int) -> None:
        """Drop the forward output of frames before ``before - margin`` (no later run needs it)."""
        keep = max(before - self.margin, 0)
        if self.y is not None and keep > self.y_start:
            self.y = self.y[keep - self.y_start:]
            self.y_start = keep

    def bound(self, reach: Reach, derivatives: int) -> float:
        """The session's error bound so far (0 when every backward pass started at its end)."""
        if not self.interior:
            return 0.0
        return reach.bound(self.block, self.x_max, self.h_min, derivatives)
