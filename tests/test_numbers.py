"""Numbers as files and options write them: what Python's float() takes beyond that is refused."""

import pytest

from pipeline.cli.common import finite, positive_int
from pipeline.numbers import NotANumber, parse_decimal, parse_float, parse_int


@pytest.mark.parametrize("text", ["1_0", "\u0661\u0662", "\uff11\uff12", "1e5_0", "abc", "", "0x10"])
def test_not_plain_ascii_decimal_is_not_a_number(text):
    with pytest.raises(NotANumber, match="is not a number"):
        parse_float(text)


@pytest.mark.parametrize("text, value", [("1e5", 1e5), (" -2.5 ", -2.5), ("+.5", 0.5), ("1E-3", 1e-3)])
def test_plain_numbers_parse(text, value):
    assert parse_float(text) == value


@pytest.mark.parametrize("text", ["nan", "inf", "-Infinity", "1e999"])
def test_non_finite_is_named(text):
    with pytest.raises(NotANumber, match="is not a finite number"):
        parse_float(text)
    assert parse_decimal(text) != 0  # a table reader takes it and checks the table at once


@pytest.mark.parametrize("text", ["1_000", "\u0661", "1.0", "1e3"])
def test_whole_numbers_are_ascii_digits(text):
    with pytest.raises(NotANumber, match="is not a whole number"):
        parse_int(text)
    assert parse_int(" 12 ") == 12


def test_option_types_use_the_same_rule():
    import argparse
    with pytest.raises(argparse.ArgumentTypeError, match="'1_0' is not a number"):
        finite("1_0")
    with pytest.raises(argparse.ArgumentTypeError, match="is not a whole number"):
        positive_int("\uff11")
