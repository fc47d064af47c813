"""A view's two timelines: ``time`` (the recording's own clock, s) and ``frame`` (index of the
kinematics frame), as the columns Rerun's ``send_columns`` takes, and which frames of a batch
get the 3-D scene."""

from __future__ import annotations

from typing import Any

import numpy as np


def times(t_s: np.ndarray, frames: np.ndarray, rounded: bool = False) -> list[Any]:
    """The time columns of rows at times ``t_s`` (s) and ``frames``. Rerun truncates an array of
    seconds to whole ns, but rounds the seconds of ``set_time``: ``rounded`` gives what
    ``set_time`` gave the rows that were once logged one by one (the muscles, the cone, the map
    images), so that their times stay what they were."""
    import rerun as rr

    if rounded:
        t_s = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn("time", duration=t_s), rr.TimeColumn("frame", sequence=frames)]


def scene_frames(frame_offset: int, n: int, scene_every: int) -> np.ndarray:
    """The batch-local indexes of the frames of a batch of ``n`` frames, the first of them frame
    ``frame_offset``, that get the 3-D scene: those whose index is a multiple of ``scene_every``."""
    local = np.arange(n)
    return local[(frame_offset + local) % max(1, int(scene_every)) == 0]
