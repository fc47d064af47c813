import json
import math

import numpy as np
import pytest

from pipeline.store.channel import Channel
from pipeline.errors import PipelineError


def _times(n):
    return np.arange(n, dtype=np.int64) * 10_000_000


def test_scalar_channel_round_trips_exactly():
    rng = np.random.default_rng(1)
    values = rng.normal(size=(20, 3)) * 1e3
    ch = Channel("/q", "pipeline.GeneralizedCoordinates", ("a", "b", "c"), ("rad", "rad", "m"), _times(20), values)
    messages = ch.encode()
    assert json.loads(messages[3]) == dict(zip(("a", "b", "c"), values[3].tolist()))
    back = Channel.decode("/q", ch.schema, ch.channel_metadata(), ch.log_time_ns, messages)
    assert np.array_equal(back.values, values)  # float repr round-trips bit for bit
    assert back.names == ch.names and back.units == ch.units


def test_vector_channel_keeps_gaps_as_nan():
    values = np.arange(4 * 2 * 3, dtype=float).reshape(4, 2, 3)
    values[1, 0] = np.nan
    ch = Channel("/markers", "pipeline.MarkerPositions", ("m1", "m2"), "m", _times(4), values)
    messages = ch.encode()
    assert json.loads(messages[1])["m1"] is None
    assert json.loads(messages[2])["m2"] == {"x": 15.0, "y": 16.0, "z": 17.0}
    back = Channel.decode("/markers", ch.schema, ch.channel_metadata(), ch.log_time_ns, messages)
    assert np.isnan(back.values[1, 0]).all()
    assert np.array_equal(back.values[~np.isnan(back.values)], values[~np.isnan(values)])
    frame = back.to_dataframe()
    assert list(frame.columns[:4]) == ["time", "m1.x", "m1.y", "m1.z"]
    assert frame["time"].iloc[2] == pytest.approx(0.02)


def test_nan_in_a_schema_without_null_is_refused_on_write():
    values = np.zeros((3, 1))
    values[2, 0] = math.nan
    ch = Channel("/q", "pipeline.GeneralizedCoordinates", ("a",), "rad", _times(3), values)
    with pytest.raises(PipelineError, match=r"channel /q: frame 2"):
        ch.encode()


def test_bad_shape_unit_and_schema_are_named():
    with pytest.raises(PipelineError, match=r"/q: values of shape \(3, 2\)"):
        Channel("/q", "pipeline.GeneralizedCoordinates", ("a",), "rad", _times(3), np.zeros((3, 2)))
    with pytest.raises(PipelineError, match=r"unit 'deg' is not one of"):
        Channel("/q", "pipeline.GeneralizedCoordinates", ("a",), "deg", _times(3), np.zeros((3, 1)))
    with pytest.raises(PipelineError, match=r"unknown schema 'pipeline.Nope'"):
        Channel("/q", "pipeline.Nope", ("a",), "rad", _times(3), np.zeros((3, 1)))
    with pytest.raises(PipelineError, match=r"times are not in increasing order"):
        Channel("/q", "pipeline.GeneralizedCoordinates", ("a",), "rad", _times(3)[::-1], np.zeros((3, 1)))


@pytest.mark.parametrize("message, why", [
    (b'{"a": "1.0"}', "must be number"),
    (b'{"a": 1.0, "b": 2.0}', "must not contain"),
    (b'{}', "must contain"),
    (b'{"a": 1.0', "Expecting"),
])
def test_messages_violating_the_schema_are_refused_on_read(message, why):
    ch = Channel("/q", "pipeline.GeneralizedCoordinates", ("a",), "rad", _times(2), np.zeros((2, 1)))
    messages = ch.encode()
    messages[1] = message
    with pytest.raises(PipelineError, match=r"channel /q: message 1 violates schema pipeline.GeneralizedCoordinates") as info:
        Channel.decode("/q", ch.schema, ch.channel_metadata(), ch.log_time_ns, messages)
    assert why in str(info.value)


def test_a_channel_takes_one_unit_for_all_names_and_array_likes():
    ch = Channel("/q", "pipeline.GeneralizedCoordinates", ["a", "b"], "rad", [0, 10, 20], [[1, 2], [3, 4], [5, 6]])
    assert ch.names == ("a", "b") and ch.units == ("rad", "rad") and dict(ch.attrs) == {}
    assert ch.log_time_ns.dtype == np.int64 and ch.values.dtype == np.float64 and ch.values.shape == (3, 2)
    assert not ch.values.flags.writeable
    with pytest.raises(PipelineError, match="2 units for 3 names"):
        Channel("/q", "pipeline.GeneralizedCoordinates", ("a", "b", "c"), ("rad", "m"), _times(1), np.zeros((1, 3)))
