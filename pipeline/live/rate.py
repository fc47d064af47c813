"""The stream's frame rate, recognised from its joint_states stamps (never assumed).

The lbr_fri_ros2_stack runs its controller_manager at ``update_rate`` 100 Hz by default, and at
200, 500 or 1000 Hz when configured; every joint_states message is stamped with its cycle's
time. The rate is the inverse of the median interval of the first :data:`FIRST_SAMPLES`
stamps (a median: one late or repeated cycle does not move it), taken as the nearest of the
stack's rates when within :data:`TOLERANCE` of it, else as measured. A configured rate (the
session's ``rate_hz``, ``--set live.rate_hz``) is a check: stamps that disagree by more than
:data:`TOLERANCE` are an error naming the topic, not a rate silently taken from either side.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from pipeline.errors import PipelineError
from pipeline.robot.limits import STACK_RATES_HZ

TOLERANCE = 0.02  # relative
# 16 stamps: 0.15 s at 100 Hz before the first frame is filtered; 15 intervals give the median
# to within a cycle's jitter.
FIRST_SAMPLES = 16


def recognise(stamps_ns: Iterable[int], topic: str, configured: Iterable[tuple[str, float]] = ()) -> float:
    """The rate (Hz) of the stamps (ns, in order), checked against each configured (name, Hz)
    whose Hz is not 0."""
    t = np.asarray(list(stamps_ns), dtype=np.int64)
    dt = np.diff(t)
    dt = dt[dt > 0]
    if len(dt) < 2:
        raise PipelineError(f"topic {topic}: {len(t)} stamps, too few to tell the rate")
    measured = 1e9 / float(np.median(dt))
    nearest = min(STACK_RATES_HZ, key=lambda r: abs(measured - r) / r)
    rate = nearest if abs(measured - nearest) / nearest <= TOLERANCE else measured
    for name, hz in configured:
        if hz and abs(measured - hz) / hz > TOLERANCE:
            raise PipelineError(f"topic {topic}: its stamps say {measured:.4g} Hz, but {name} is {hz:g} Hz "
                                f"(differ by {abs(measured - hz) / hz:.0%}; set it to 0 to take the stamps' rate)")
    return rate
