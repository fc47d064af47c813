"""What the frame loop hands the recorder for each frame: plain arrays, in a module of their own
so that the recorder unpickles them without importing the engine (its models and stages take
1.5 s to import)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FrameOutputs:
    """One frame's outputs: what the live recording and viewer get (the rest stays here)."""

    q: np.ndarray
    elbow_wrench: np.ndarray
    skipped: bool = False
    solved: bool = False
    x: np.ndarray | None = None  # activations then reserve controls
    gh: np.ndarray | None = None  # force on the glenoid (3), angle, limit
    status: np.ndarray | None = None  # solver status row
    strain: np.ndarray | None = None  # tendon strain of the 8 rotator-cuff elements (%)
    ahead: bool = False  # matrices built ahead by the helper from the predicted pose
    helper_late: bool = False  # the helper had not built them in time; built here instead
