"""A robot stream's rate, from its stamps (never assumed): the one rule the ingest of a bag and
live mode both follow, so that a session's frames have one rate however they are read.

The lbr_fri_ros2_stack runs its controller_manager at ``update_rate`` 100 Hz by default, and at
200, 500 or 1000 Hz when configured (:data:`pipeline.robot.limits.STACK_RATES_HZ`); every
joint_states message is stamped with its cycle's time. The rate is the inverse of the median
interval between distinct stamps (a median: one late or repeated cycle does not move it), taken
as the nearest of the stack's rates when within :data:`TOLERANCE` of it, else as measured. A
configured rate (the session's ``rate_hz``, ``--set live.rate_hz``) is a check: stamps that
disagree by more than :data:`TOLERANCE` are an error naming the topic and the setting
(:class:`RateMismatch`), not a rate silently taken from either side.

A bag's ingest measures all its stamps; live mode the first :data:`FIRST_SAMPLES` of the stream
(:mod:`pipeline.live.sources`), since its frames are filtered from the start.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from pipeline.errors import TopicError
from pipeline.robot.limits import STACK_RATES_HZ

TOLERANCE = 0.02  # relative
# 16 stamps: 0.15 s at 100 Hz before the first frame is filtered; 15 intervals give the median
# to within a cycle's jitter.
FIRST_SAMPLES = 16

Configured = Iterable[tuple[str, float]]  # (the setting's name as the user knows it, Hz; 0: not set)


class RateMismatch(TopicError):
    """A topic's stamps and a configured rate disagree: ``measured_hz``, the ``setting`` and its
    ``configured_hz``."""

    def __init__(self, topic: str, measured_hz: float, setting: str, configured_hz: float):
        self.measured_hz, self.setting, self.configured_hz = measured_hz, setting, configured_hz
        off = abs(measured_hz - configured_hz) / configured_hz
        super().__init__(topic, f"its stamps say {measured_hz:.4g} Hz, but {setting} is {configured_hz:g} Hz "
                                f"(differ by {off:.0%}; set it to 0 to take the stamps' rate)")


def measured(stamps_ns: Iterable[int], topic: str) -> float:
    """1 / the median interval (Hz) between the stamps' distinct values (ns, in order)."""
    t = np.asarray(list(stamps_ns), dtype=np.int64)
    dt = np.diff(t)
    dt = dt[dt > 0]
    if len(dt) < 1:
        raise TopicError(topic, f"{len(t)} stamps, too few to tell the rate")
    return 1e9 / float(np.median(dt))


def stack_rate(hz: float) -> float | None:
    """The stack's rate ``hz`` is (within :data:`TOLERANCE`), or None when it is none of them."""
    nearest = min(STACK_RATES_HZ, key=lambda r: abs(hz - r) / r)
    return nearest if abs(hz - nearest) / nearest <= TOLERANCE else None


def snapped(hz: float) -> float:
    """A measured rate as the stream's: the stack's rate it is, else as measured."""
    return stack_rate(hz) or hz


def check(measured_hz: float, topic: str, configured: Configured = ()) -> None:
    """Refuse a measured rate that a configured (name, Hz) other than 0 disagrees with."""
    for name, hz in configured:
        if hz and abs(measured_hz - hz) / hz > TOLERANCE:
            raise RateMismatch(topic, measured_hz, name, hz)


def recognise(stamps_ns: Iterable[int], topic: str, configured: Configured = (), least: int = 2) -> float:
    """The stream's rate (Hz) from its stamps, checked against each configured rate. ``least``:
    the intervals needed (a live stream's first stamps may hold a late cycle; a bag's cleaned
    topic has every one of its stamps)."""
    t = np.asarray(list(stamps_ns), dtype=np.int64)
    if int((np.diff(t) > 0).sum()) < least:
        raise TopicError(topic, f"{len(t)} stamps, too few to tell the rate")
    hz = measured(t, topic)
    check(hz, topic, configured)
    return snapped(hz)
