"""Parameters as users set them: ``--set PREFIX.NAME=VALUE`` parsed as the field's type and checked
against its declared range (a dataclass field's ``metadata``: minimum, above, maximum, choices,
length), renamed parameters still taken with a warning. Stages, resources and live mode declare
their parameters as frozen dataclasses; this is how any of them is overridden."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from typing import Any, Callable, Mapping

from pipeline.errors import OptionError
from pipeline.numbers import parse_decimal, parse_int


class RenamedParameter(FutureWarning):
    """A parameter set by its old name (a field's ``renamed_from``): taken, and said once, so
    that a user's scripts keep working while they learn the new name (the CLI prints it as
    ``warning: ...``)."""


def _renamed(params: Any, overrides: Mapping[str, str], prefix: str) -> dict[str, str]:
    """``overrides`` with each old name of a field (its metadata's ``renamed_from``) as the new."""
    new_of = {f.metadata["renamed_from"]: f.name for f in dataclasses.fields(params) if "renamed_from" in f.metadata}
    out = {}
    for key, text in overrides.items():
        if key in new_of:
            new = new_of[key]
            if new in overrides:
                raise OptionError.setting(f"{prefix}.{key}", f"is the old name of {prefix}.{new}, given too: give one")
            warnings.warn(f"option --set {prefix}.{key}: renamed {prefix}.{new} (the old name still works, for now)",
                          RenamedParameter, stacklevel=3)
            key = new
        out[key] = text
    return out


# Stage parameters that became the safety profile's (pipeline.safety), where each is set now.
MOVED_TO_SAFETY = {
    "maps.threshold_pct": 'safety.threshold_pct=PCT (every element) or safety.thresholds_pct={"NAME": PCT}',
    "guidance.threshold_pct": 'safety.threshold_pct=PCT (every element) or safety.thresholds_pct={"NAME": PCT}',
    "guidance.warning_margin_pp": "safety.warning_margin_pp=PP",
    "guidance.horizon_s": "safety.horizon_s=S",
    "guidance.max_force_n": "safety.max_force_n=N",
}


def override_params(params: Any, overrides: Mapping[str, str], prefix: str, owner: str) -> Any:
    """A copy of ``params`` (a frozen dataclass) with the named fields replaced, each value
    parsed from text as its field's type; ``--set PREFIX.NAME=VALUE`` with an unknown NAME is
    an error saying ``owner`` has no such parameter."""
    fields = [f.name for f in dataclasses.fields(params)]
    changes = {}
    for key, text in _renamed(params, overrides, prefix).items():
        if f"{prefix}.{key}" in MOVED_TO_SAFETY:
            raise OptionError.setting(f"{prefix}.{key}", f"is now the patient's safety profile's: --set "
                                                         f"{MOVED_TO_SAFETY[f'{prefix}.{key}']}, or the session file's "
                                                         "[safety] table")
        if key not in fields:
            raise OptionError.setting(f"{prefix}.{key}", f"{owner} has no parameter {key!r} "
                                                         f"(parameters: {', '.join(fields) or 'none'})")
        changes[key] = _parse_value(prefix, key, text, getattr(params, key), _range(params, prefix, key))
    return dataclasses.replace(params, **changes)


RANGE_KEYS = ("minimum", "above", "maximum", "choices", "length")


def _range(params: Any, prefix: str, key: str) -> Mapping[str, Any] | None:
    """A parameter's declared range (its field's metadata), or None for one without."""
    meta = next(f.metadata for f in dataclasses.fields(params) if f.name == key)
    return meta if any(k in meta for k in RANGE_KEYS) else None


def ranges(params: Any, prefix: str) -> dict[str, Mapping[str, Any]]:
    """Every declared range of ``params``' fields, by ``PREFIX.NAME``."""
    found = {f"{prefix}.{f.name}": _range(params, prefix, f.name) for f in dataclasses.fields(params)}
    return {k: v for k, v in found.items() if v is not None}


def _number_in_range(value: object, bounds: Mapping[str, Any] | None) -> str:
    """What is wrong with one number of a parameter ("" when nothing is)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{json.dumps(value)} is not a number"
    if not math.isfinite(value):
        return f"{value} is not a finite number"
    if bounds is None:
        return ""
    minimum, maximum, above = bounds.get("minimum"), bounds.get("maximum"), bool(bounds.get("above", False))
    if minimum is not None and (value < minimum or (above and value == minimum)):
        return f"{_shown(value)} is not {'above' if above else 'at least'} {_shown(minimum)}" + _span(bounds)
    if maximum is not None and value > maximum:
        return f"{_shown(value)} is above the maximum {_shown(maximum)}" + _span(bounds)
    return ""


def _shown(x: float) -> str:
    """A number as the user would write it: a whole one in full, another in %g."""
    return str(x) if isinstance(x, int) else f"{x:g}"


def _span(bounds: Mapping[str, Any]) -> str:
    """`` (expected MIN..MAX)`` for a range with both ends, else ""."""
    minimum, maximum = bounds.get("minimum"), bounds.get("maximum")
    if minimum is None or maximum is None:
        return ""
    return f" (expected {'above ' if bounds.get('above') else ''}{_shown(minimum)} to {_shown(maximum)})"


def _choice(key: str, value: str, bounds: Mapping[str, Any] | None) -> str:
    """What is wrong with a string parameter's value ("" when nothing is)."""
    choices = (bounds or {}).get("choices")
    if choices and value not in choices:
        return f"unknown {key} {value!r} (one of {', '.join(choices)})"
    return ""


def _parse_value(stage: str, key: str, text: str, current: Any, bounds: Mapping[str, Any] | None = None) -> Any:
    shown = text if len(text) <= 60 else text[:60] + "..."

    def where(reason: str) -> OptionError:
        return OptionError.setting(f"{stage}.{key}", reason, shown)

    try:
        if isinstance(current, bool):
            lowered = text.strip().lower()
            if lowered not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError
            return lowered in ("true", "1", "yes", "on")
        if isinstance(current, (int, float)):
            value: Any = parse_int(text) if isinstance(current, int) else parse_decimal(text)
            wrong = _number_in_range(value, bounds)
            if wrong:
                raise where(wrong)
            return value
        if isinstance(current, str):
            wrong = _choice(key, text, bounds)
            if wrong:
                raise where(wrong)
            return text
        if isinstance(current, tuple):
            value = _json(where, text, current)
            value = tuple(value) if isinstance(value, list) else (value,)
            return _tuple_like(where, key, value, current, bounds)
        if current is None:
            return _json(where, text, current)
    except ValueError:
        # The type's name, as the message has always said it, and what it means.
        kind = {int: "an int (a whole number)", float: "a float (a number)"}.get(type(current),
                                                                                f"a {type(current).__name__}")
        raise where(f"expected {kind}") from None
    raise where(f"parameters of type {type(current).__name__} cannot be set from the command line")


def _json(where: Callable[[str], OptionError], text: str, current: Any) -> Any:
    """A --set value written as JSON; nesting deep enough to exhaust the parser's stack is not
    a list of numbers (or of strings) either."""
    try:
        return json.loads(text)
    except RecursionError:
        kind = "strings" if current and all(isinstance(x, str) for x in current) else "numbers"
        raise where(f"expected a list of {kind} (not nested lists)") from None


def _tuple_like(where: Callable[[str], OptionError], key: str, value: tuple, current: tuple,
                bounds: Mapping[str, Any] | None) -> tuple:
    """A tuple parameter's new value, its items of the default's kind: finite numbers (in the
    parameter's range) for a tuple of numbers, strings (of its choices) for one of strings, as
    many as its declared length."""
    length = (bounds or {}).get("length")
    if length is not None and len(value) != length:
        raise where(f"expected a list of {length} values, got {len(value)}")
    if current and all(isinstance(x, str) for x in current):
        if not all(isinstance(x, str) for x in value):
            raise where("expected a list of strings")
        for x in value:
            wrong = _choice(key, x, bounds)
            if wrong:
                raise where(wrong)
        return value
    if current and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in current):
        for x in value:
            wrong = _number_in_range(x, bounds)
            if wrong:
                raise where(wrong)
        return tuple(float(x) for x in value)
    return value
