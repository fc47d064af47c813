"""What the frame loop hands the recorder for each frame: plain arrays, in a module of their own
so that the recorder unpickles them without importing the engine (its models and stages take
1.5 s to import)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FrameOutputs:
    """One frame's outputs: what the live recording and viewer get (the rest stays here).

    ``values``: the frame's row of each channel the live steps filled, by catalogue topic, in
    the steps' order (a skipped frame's solve rows are NaN)."""

    values: dict[str, np.ndarray]
    skipped: bool = False
    solved: bool = False
    ahead: bool = False  # matrices built ahead by the helper from the predicted pose
    helper_late: bool = False  # the helper had not built them in time; built here instead
    prediction_error: float = float("nan")  # rad, the pose's distance from its prediction (when ahead)
