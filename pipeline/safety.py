"""A patient's safety profile: the strain each rotator-cuff tendon may reach, and how the guidance
may act near it.

One profile serves the whole pipeline: the maps' unsafe poses and threshold crossings, the
guidance's margins, warnings and restoring force, the views and the reports all take their
thresholds from it. It is written once, by the clinician, in the session file::

    [safety]
    threshold_pct = 5.0                          # every element's, unless named below
    thresholds_pct = { Supraspinatus = 3.0 }     # a muscle (all its elements) or one element
    warning_margin_pp = 1.0
    horizon_s = 1.0
    max_force_n = 10.0
    max_estimate_age_ms = 50.0

and travels with the session into every recording made from it (ingest, live). A recording
without a session (a motion-capture trial) has the defaults. A run can change it for one run,
``--set safety.NAME=VALUE`` (``--set 'safety.thresholds_pct={"Supraspinatus_A": 2.5}'``): the
stages' provenance records that, and a stage run with another profile is stale.

Names: a muscle (``Infraspinatus``, ``Subscapularis``, ``Supraspinatus``, ``TeresMinor``) sets
each of its elements; an element (``Supraspinatus_A``) sets itself, before its muscle's value.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from pipeline.catalogue import RC_ELEMENTS
from pipeline.errors import PipelineError

MUSCLES = tuple(dict.fromkeys(e.split("_")[0] for e in RC_ELEMENTS))  # Infraspinatus, Subscapularis, ...


class SafetyError(ValueError):
    """What is wrong with one field of a profile: ``name`` and the rest of the line."""

    def __init__(self, name: str, detail: str):
        self.name, self.detail = name, detail
        super().__init__(f"{name}{detail}")

    def __reduce__(self):  # whole across processes (a worker's error reaches its caller as raised)
        return (SafetyError, (self.name, self.detail))


@dataclass(frozen=True)
class Safety:
    # Every element's strain threshold (%), unless named in thresholds_pct. 5 % is the maps'
    # long-standing default; a tear's own tendon is given lower.
    threshold_pct: float = field(default=5.0, metadata={"minimum": 0, "above": True, "maximum": 100.0})
    # (muscle or element, threshold %) pairs; a table in a session file
    thresholds_pct: tuple[tuple[str, float], ...] = ()
    # a margin below this (percentage points) is a warning
    warning_margin_pp: float = field(default=1.0, metadata={"minimum": 0, "above": True, "maximum": 50.0})
    # how far ahead the current movement is followed for a warning (s)
    horizon_s: float = field(default=1.0, metadata={"minimum": 0, "above": True, "maximum": 10.0})
    # the largest force the robot may add at the elbow (N); 0: none
    max_force_n: float = field(default=10.0, metadata={"minimum": 0, "maximum": 50.0})
    # An estimate older than this (ms, from its joint sample) is not acted on: the command goes
    # to zero. 1 ms is a frame at 1 kHz; beyond a second the estimate is of another movement.
    max_estimate_age_ms: float = field(default=50.0, metadata={"minimum": 1.0, "maximum": 1000.0})

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name != "thresholds_pct":
                _in_range(f.name, getattr(self, f.name), f.metadata)
        for name, value in self.thresholds_pct:
            if name not in MUSCLES and name not in RC_ELEMENTS:
                raise SafetyError("thresholds_pct", f" names {name[:40]!r}, no rotator-cuff muscle ({', '.join(MUSCLES)}) "
                                                    f"or element ({', '.join(RC_ELEMENTS)})")
            _in_range(f"thresholds_pct.{name}", value, _field("threshold_pct").metadata)
        names = [n for n, _ in self.thresholds_pct]
        if len(set(names)) != len(names):
            twice = next(n for n in names if names.count(n) > 1)
            raise SafetyError("thresholds_pct", f" names {twice!r} twice")

    def per_element(self) -> tuple[float, ...]:
        """Each element's threshold (%), in :data:`~pipeline.catalogue.RC_ELEMENTS`' order: its
        own, else its muscle's, else ``threshold_pct``."""
        given = dict(self.thresholds_pct)
        return tuple(float(given.get(e, given.get(e.split("_")[0], self.threshold_pct))) for e in RC_ELEMENTS)

    def as_table(self) -> dict[str, Any]:
        """As a session file's ``[safety]`` table (and a recording's session JSON) writes it."""
        return {**{f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "thresholds_pct"},
                "thresholds_pct": dict(self.thresholds_pct)}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_table(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_table(cls, doc: object, base: "Safety | None" = None) -> "Safety":
        """A profile from a ``[safety]`` table (or a recording's JSON of one), each value checked;
        fields it leaves out are ``base``'s (default: the defaults). Raises :class:`SafetyError`."""
        if not isinstance(doc, Mapping):
            raise SafetyError("", f": expected a table of safety settings, got {type(doc).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(doc) - set(names))
        if unknown:
            raise SafetyError(unknown[0], f" is no safety setting (known: {', '.join(names)})")
        values: dict[str, Any] = {}
        for name, value in doc.items():
            if name == "thresholds_pct":
                # Laid over base's names: those given change, the others stay (a run's
                # --threshold Supraspinatus_A=3 keeps the session's Infraspinatus = 4).
                given = dict(_thresholds(value))
                kept = [(n, v) for n, v in (base.thresholds_pct if base else ()) if n not in given]
                values[name] = tuple(kept) + tuple(given.items())
            else:
                values[name] = _number(name, value)
        return dataclasses.replace(base or cls(), **values)


def _field(name: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(Safety) if f.name == name)


def _number(name: str, value: object) -> float:
    # bool is an int in Python, and TOML's true is never meant as 1.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SafetyError(name, f": expected a number, got {value!r}"[:200])
    return float(value)


def _thresholds(value: object) -> tuple[tuple[str, float], ...]:
    # A table (the session file, the recording's JSON) or [name, value] pairs (dataclasses.asdict).
    if isinstance(value, Mapping):
        items = list(value.items())
    elif isinstance(value, (list, tuple)) and all(isinstance(v, (list, tuple)) and len(v) == 2 for v in value):
        items = [tuple(v) for v in value]
    else:
        raise SafetyError("thresholds_pct", f": expected a table of NAME = threshold (%), got {value!r}"[:200])
    out = []
    for name, pct in items:
        if not isinstance(name, str):
            raise SafetyError("thresholds_pct", f": {name!r} is not a name")
        out.append((name, _number(f"thresholds_pct.{name}", pct)))
    return tuple(out)


def _in_range(name: str, value: float, meta: Mapping[str, Any]) -> None:
    if not math.isfinite(value):
        raise SafetyError(name, f" is {value}, not a finite number")
    low, high, above = meta.get("minimum"), meta.get("maximum"), meta.get("above", False)
    if (low is not None and (value < low or (above and value == low))) or (high is not None and value > high):
        span = f"above {low:g} and at most {high:g}" if above else f"from {low:g} to {high:g}"
        raise SafetyError(name, f" must be {span}, got {value:g}")


def session_max_gap_s(meta: Mapping[str, str]) -> float:
    """The session's ``max_gap_s`` from a recording's metadata: at a gap that long live mode
    restarts its estimators and its guidance, and the guidance stage restarts on the same
    frames. No session (a trial's recording), or none given: infinite (no restarts). What is
    wrong in the session's JSON is said by :func:`of_metadata`, which reads it first."""
    try:
        doc = json.loads(meta.get("session", "null"))
    except (ValueError, TypeError, RecursionError):
        return math.inf
    gap = doc.get("max_gap_s") if isinstance(doc, dict) else None
    return float(gap) if isinstance(gap, (int, float)) and not isinstance(gap, bool) and gap > 0 else math.inf


def of_metadata(meta: Mapping[str, str]) -> Safety:
    """The profile a recording carries in its session's JSON (the defaults without one, or
    without a ``safety`` table in it). Read here rather than through the session's own reader,
    which the layers below the robot's may not import; what it finds wrong is one line."""
    text = meta.get("session")
    if text is None:
        return Safety()
    where = "metadata recording.session"
    try:
        doc = json.loads(text)
    except (ValueError, TypeError, RecursionError):
        raise PipelineError(f"{where}: not valid JSON session settings") from None
    if not isinstance(doc, dict) or "safety" not in doc:
        return Safety()
    try:
        return Safety.from_table(doc["safety"])
    except SafetyError as bad:
        raise PipelineError(f"{where}: session setting 'safety{'.' + bad.name if bad.name else ''}'{bad.detail}") from None


@dataclass(frozen=True)
class SafetySettings:
    """The ``safety`` resource's parameters: this run's ``--set safety.NAME=VALUE``, as given
    (JSON values), laid over each recording's own profile."""

    given: tuple[tuple[str, str], ...] = ()

    @classmethod
    def parse(cls, settings: Mapping[str, str]) -> "SafetySettings":
        """From ``--set safety.NAME=TEXT`` options, each checked against the defaults now, so
        that a wrong one is said before any recording is read. Raises :class:`SafetyError`."""
        out = cls(tuple(sorted(settings.items())))
        out.over(Safety())
        return out

    def over(self, profile: Safety) -> Safety:
        doc = {}
        for name, text in self.given:
            try:
                doc[name] = json.loads(text)
            except (ValueError, RecursionError):  # RecursionError: nested past json's stack
                raise SafetyError(name, ': not a JSON value (a number, or a table {"Supraspinatus": 3.0})') from None
        return Safety.from_table(doc, profile)
