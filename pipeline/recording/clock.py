"""When a session happened: a recording's *epoch*, the source clock's time of session time 0.

Channels count time from the session's start (:attr:`pipeline.store.channel.Channel.log_time_ns`):
the stages compute in float seconds, where a Unix time (~1.7e9 s) would keep only ~0.2 us and
change their results. The file keeps the source's own clock instead: each message's log and
publish time is the epoch plus its session time, so Foxglove and any MCAP tool show the real
date, and a robot recording's log times are its bag's ROS time to the nanosecond. The
recording's readers give session time back (:class:`pipeline.recording.Recording`), and its
writers add the epoch again (:mod:`pipeline.recording.writer`), so a stage appended later is on
the same clock.

The epoch lives in one place, the ``recording`` metadata record (covered by the metadata
digests and by every stage's provenance): :data:`EPOCH_KEY` (ns since the Unix epoch, on the
source's clock) and :data:`CLOCK_KEY` (what that clock is: ``ROS time``, a dataset's date, a
stated epoch). A recording without them was written before recordings kept the source's clock:
its log times are session time (epoch 0), as they always were.

A source says its epoch with those keys in the metadata it gives :func:`pipeline.recording.create`;
the robot ingest (:mod:`pipeline.sources.ros2`) says it as ``start_stamp_ns``, its bag's first
stamp on the ROS clock, which is the same thing (:func:`of_source`).
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from typing import Mapping

from pipeline.errors import PipelineError

EPOCH_KEY = "epoch_ns"
CLOCK_KEY = "clock"
# The robot ingest's name for its epoch (the bag's first stamp, ROS time).
ROS_START_KEY = "start_stamp_ns"
ROS_TIME = "ROS time"
# Log times are uint64 in MCAP, and int64 here (numpy, the digests): an epoch plus a session's
# times stays below 2**63 ns (the year 2262).
MAX_NS = (1 << 63) - 1


@dataclass(frozen=True)
class Clock:
    """A recording's epoch (ns on the source's clock at session time 0) and what clock it is on
    (``""``: none kept, the epoch is 0 and the session's date unknown)."""

    epoch_ns: int = 0
    name: str = ""

    @property
    def known(self) -> bool:
        return bool(self.name)

    def utc(self, t_ns: int = 0) -> str:
        """Session time ``t_ns`` as a UTC date and time, ISO 8601 (``2023-11-14T22:13:20.5Z``)."""
        return utc(self.epoch_ns + t_ns)

    def at(self, t_ns: int) -> "Clock":
        """The clock whose session time 0 is this one's ``t_ns`` (an unknown one stays unknown)."""
        return Clock(self.epoch_ns + int(t_ns), self.name) if self.known else NO_CLOCK

    def record(self) -> dict[str, str]:
        """The keys that keep this clock in the ``recording`` record (none for an unknown clock)."""
        return {EPOCH_KEY: str(self.epoch_ns), CLOCK_KEY: self.name} if self.known else {}


NO_CLOCK = Clock()


def utc(ns: int) -> str:
    """Unix nanoseconds as ISO 8601 UTC, to the nanosecond when the time has them (at least ms)."""
    seconds, frac = divmod(int(ns), 1_000_000_000)
    day = datetime.datetime.fromtimestamp(seconds, datetime.timezone.utc)
    digits = f"{frac:09d}".rstrip("0").ljust(3, "0")
    return f"{day:%Y-%m-%dT%H:%M:%S}.{digits}Z"


def parse_ns(text: str) -> int:
    """A time in ns as the metadata keeps it: decimal digits, 0 to :data:`MAX_NS` (ValueError else)."""
    if not (text.isascii() and text.isdigit()) or len(text) > 19 or int(text) > MAX_NS:
        raise ValueError(f"{text[:40]!r} is not a time in ns from 0 to {MAX_NS}")
    return int(text)


def of_recording(record: Mapping[str, str]) -> Clock:
    """The clock a recording's log times are on, from its ``recording`` record (checked when it
    was opened, :mod:`pipeline.recording.checks`)."""
    if EPOCH_KEY not in record:
        return NO_CLOCK
    return Clock(parse_ns(record[EPOCH_KEY]), record.get(CLOCK_KEY) or "stated epoch")


def of_source(record: Mapping[str, str], where: str = "") -> Clock:
    """The clock a source gives in its ``recording`` record: its :data:`EPOCH_KEY` and
    :data:`CLOCK_KEY`, else the robot ingest's ``start_stamp_ns`` (ROS time), else none. Also
    what a replayed recording's session times count from: a robot recording ingested before
    recordings kept the clock has session times from its ``start_stamp_ns`` all the same."""
    for key, default in ((EPOCH_KEY, "stated epoch"), (ROS_START_KEY, ROS_TIME)):
        if key in record:
            try:
                epoch = parse_ns(record[key])
            except ValueError as exc:
                raise PipelineError(f"{where or 'metadata'}: recording.{key} {exc}") from None
            return Clock(epoch, record.get(CLOCK_KEY) or default)
    return NO_CLOCK
