"""Numbers as people and instruments write them: ASCII decimal or scientific notation.

Python's ``float()`` and ``int()`` take more than a file format or an option means: ``1_0``
(digit grouping), Arabic-Indic or full-width digits, ``infinity``. A value in a .trc file, a
header, an option or a ``--set`` is refused unless it is plain ASCII without underscores, and a
float unless it is finite. The one place this is decided; each caller words its own error around
the reason given here (the file and line, the option, the key).
"""

from __future__ import annotations

import math


class NotANumber(ValueError):
    """``str(error)`` is what is wrong, without the text: ``is not a number``, ``is not a
    finite number`` or ``is not a whole number``; the caller quotes the text as its format does."""


def _plain(text: str) -> bool:
    return text.isascii() and "_" not in text


def parse_decimal(text: str) -> float:
    """A number written in ASCII (surrounding whitespace allowed), ``nan`` and ``inf`` included
    for a reader that checks a whole table at once and knows what a gap is; else NotANumber."""
    try:
        if not _plain(text):
            raise ValueError
        return float(text)
    except ValueError:
        raise NotANumber("is not a number") from None


def parse_float(text: str) -> float:
    """A finite number written in ASCII (surrounding whitespace allowed), else NotANumber."""
    value = parse_decimal(text)
    if not math.isfinite(value):
        raise NotANumber("is not a finite number")
    return value


def parse_int(text: str) -> int:
    """A whole number written in ASCII digits (an optional sign), else NotANumber."""
    try:
        if not _plain(text):
            raise ValueError
        return int(text)
    except ValueError:
        raise NotANumber("is not a whole number") from None
