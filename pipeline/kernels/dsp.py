"""Signal processing shared by stages and reports."""

from __future__ import annotations

import numpy as np
from scipy import signal


def filtfilt_matlab(sos: np.ndarray, x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Zero-phase filtering as MATLAB's ``filtfilt(b, a, x)``: odd extension of
    3 (nfilt - 1) = 3 x order samples at each end (scipy's default for sections is
    3 (2 n_sections + 1)). The published pipelines filtered this way; the edges of a record, and
    anything taken from them (an envelope's minimum), depend on it."""
    order = 2 * len(sos) - int(sos[-1, 2] == 0 and sos[-1, 5] == 0)
    return signal.sosfiltfilt(sos, x, axis=axis, padtype="odd", padlen=3 * order)
