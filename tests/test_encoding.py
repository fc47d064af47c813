"""The protobuf frame codec (pipeline.store.encoding), checked against the real protobuf runtime and
the real MCAP protobuf reader, not against itself."""

from __future__ import annotations

import io

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from pipeline.store.channel import Channel
from pipeline.store.encoding import MESSAGE_ENCODING, SCHEMA_ENCODING, FrameCodec, codec, field_names
from pipeline.errors import PipelineError

# Names as the model spells them, a few that are not protobuf identifiers, and enough of them
# (> 15) that field numbers 16.. need two-byte tags.
NAMES = tuple(f"muscle_{i}" for i in range(20)) + ("DELT1", "3rd.head", "a b", "a_b", "x-y")
K = len(NAMES)


def _scalars(n: int, k: int = K, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, k))
    v[3, 2] = np.nan
    v[5, :] = np.nan  # a frame with no solution
    v[6, 4], v[6, 5] = 0.0, -0.0  # proto3 would omit zeros; we write them, and keep -0.0
    v[7, 20] = 1e-310  # subnormal
    return v


def _points(n: int, k: int = K, seed: int = 1) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, k, 3))
    v[2, 0] = np.nan  # a marker gap
    v[4, k - 1] = np.nan
    return v


def _message_class(c: FrameCodec):
    """The message class google.protobuf builds from the schema we store, nothing of ours."""
    files = descriptor_pb2.FileDescriptorSet.FromString(c.schema_data())
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(c.schema))


def _one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text
    return text


# --- layout and names ----------------------------------------------------------------------


def test_field_names_follow_the_documented_rule():
    assert field_names(("ok", "a.b", "a_b", "1x", "", "a b", "_2")) == ("ok", "a_b_2", "a_b", "_1x", "_", "a_b_3", "_2")
    # a nested type's name is taken: a field may not share it
    assert field_names(("Vector3", "v"), reserved=("Vector3",)) == ("Vector3_2", "v")


def test_message_size_counts_one_and_two_byte_tags():
    assert codec("pipeline.ActuatorControls", NAMES).message_size == 15 * (1 + 8) + (K - 15) * (2 + 8)
    assert codec("pipeline.MarkerPositions", NAMES).message_size == 15 * (1 + 1 + 27) + (K - 15) * (2 + 1 + 27)
    # 46 x 37 uint16 = 3404 bytes: a two-byte varint length
    assert codec("pipeline.StrainMap", NAMES, (46, 37)).message_size == 15 * (1 + 2 + 3404) + (K - 15) * (2 + 2 + 3404)
    assert SCHEMA_ENCODING == MESSAGE_ENCODING == "protobuf"


def test_codec_is_cached_and_schema_data_is_deterministic():
    a = codec("pipeline.ActuatorControls", NAMES)
    assert codec("pipeline.ActuatorControls", NAMES) is a
    fresh = FrameCodec("pipeline.ActuatorControls", NAMES, "scalar")
    assert fresh.schema_data() == a.schema_data()
    files = descriptor_pb2.FileDescriptorSet.FromString(a.schema_data())
    (proto,) = files.file
    assert (proto.name, proto.package, proto.syntax) == ("pipeline.ActuatorControls.proto", "pipeline", "proto3")
    assert [f.number for f in proto.message_type[0].field] == list(range(1, K + 1))
    assert [f.json_name for f in proto.message_type[0].field] == list(NAMES)


def test_codec_reads_kind_and_dtype_from_the_schema_files():
    assert codec("pipeline.ActuatorControls", NAMES).value == "scalar"
    assert codec("pipeline.MarkerPositions", NAMES).value == "vector3"
    grid = codec("pipeline.PoseMask", ("mask",), (3, 4))
    assert grid.value == "grid" and grid.grid_dtype == np.uint16 and grid.grid_shape == (3, 4)
    with pytest.raises(PipelineError, match=r"unknown schema 'pipeline.Nope'") as err:
        codec("pipeline.Nope", NAMES)
    _one_line(err)
    with pytest.raises(PipelineError, match=r"pipeline.StrainMap: a grid channel's codec needs its shape"):
        codec("pipeline.StrainMap", NAMES)
    with pytest.raises(PipelineError, match=r"grid_shape given for a scalar channel"):
        codec("pipeline.ActuatorControls", NAMES, (3, 4))


# --- round trips ---------------------------------------------------------------------------


def test_scalar_round_trip_is_bit_exact():
    c = codec("pipeline.ActuatorControls", NAMES)
    v = _scalars(40)
    m = c.encode(v)
    assert m.dtype == np.uint8 and m.shape == (40, c.message_size) and m.flags.c_contiguous
    back = c.decode(m, "/rmr/activation")
    assert back.dtype == np.float64 and back.shape == v.shape
    assert np.array_equal(back.view(np.uint64), v.view(np.uint64))  # NaN, -0.0 and subnormals too


def test_vector3_round_trip_keeps_gaps():
    c = codec("pipeline.MarkerPositions", NAMES)
    v = _points(30)
    back = c.decode(c.encode(v), "/markers")
    assert back.shape == (30, K, 3)
    assert np.array_equal(back, v, equal_nan=True)
    assert np.isnan(back[2, 0]).all() and np.isfinite(back[2, 1:]).all()


@pytest.mark.parametrize("schema, dtype", [("pipeline.StrainMap", "uint16"), (None, "int16")])
def test_grid_round_trip(schema, dtype):
    # The schemas only have uint16 grids; int16 (signed, negative values) goes through the
    # constructor, as a future schema's x-dtype would.
    shape = (46, 37)
    c = codec(schema, NAMES, shape) if schema else FrameCodec("pipeline.SignedMap", NAMES, "grid", shape, dtype)
    info = np.iinfo(dtype)
    g = np.random.default_rng(2).integers(info.min, info.max, size=(4, K) + shape, endpoint=True, dtype=dtype)
    g[0, 0, 0, 0], g[1, 0, 0, 0] = info.min, info.max
    back = c.decode(c.encode(g), "/maps")
    assert back.dtype == np.dtype(dtype) and np.array_equal(back, g)
    # a wider integer array is accepted when it fits
    assert np.array_equal(c.decode(c.encode(g.astype(np.int64))), g)


def test_no_frames():
    c = codec("pipeline.MarkerPositions", NAMES)
    m = c.encode(np.empty((0, K, 3)))
    assert m.shape == (0, c.message_size)
    assert c.decode(m).shape == (0, K, 3)


def test_stack_gives_decode_its_array():
    c = codec("pipeline.ActuatorControls", NAMES)
    v = _scalars(10)
    messages = [row.tobytes() for row in c.encode(v)]
    assert np.array_equal(c.decode(c.stack(messages)), v, equal_nan=True)


# --- what other readers see ----------------------------------------------------------------


@pytest.mark.parametrize("k", [K, 2100])  # 2100: field numbers >= 2048 take three-byte tags
def test_google_protobuf_reads_scalars(k):
    names = NAMES if k == K else tuple(f"v{i}" for i in range(k))
    c = FrameCodec("pipeline.ActuatorControls", names, "scalar")
    v = _scalars(8, k)
    cls = _message_class(c)
    for i, raw in enumerate(c.encode(v)):
        msg = cls.FromString(raw.tobytes())
        got = np.array([getattr(msg, f) for f in c.field_names])
        assert np.array_equal(got.view(np.uint64), v[i].view(np.uint64))
    # JSON mapping (what Foxglove's panels show) uses the original names
    msg = cls.FromString(c.encode(v)[0].tobytes())
    as_json = json_format.MessageToDict(msg)
    assert list(as_json) == list(names)
    assert as_json[names[21 if k == K else 0]] == v[0, 21 if k == K else 0]


def test_google_protobuf_reads_vectors_and_grids():
    vc = codec("pipeline.MarkerPositions", NAMES)
    v = _points(5)
    cls = _message_class(vc)
    for i, raw in enumerate(vc.encode(v)):
        msg = cls.FromString(raw.tobytes())
        got = np.array([[getattr(msg, f).x, getattr(msg, f).y, getattr(msg, f).z] for f in vc.field_names])
        assert np.array_equal(got, v[i], equal_nan=True)

    gc = codec("pipeline.StrainMap", NAMES, (5, 7))
    g = np.random.default_rng(3).integers(0, 65535, size=(3, K, 5, 7), dtype=np.uint16)
    cls = _message_class(gc)
    for i, raw in enumerate(gc.encode(g)):
        msg = cls.FromString(raw.tobytes())
        got = np.stack([np.frombuffer(getattr(msg, f), dtype="<u2").reshape(5, 7) for f in gc.field_names])
        assert np.array_equal(got, g[i])


def test_mcap_protobuf_reader_decodes_a_real_file():
    channels = {
        "/rmr/activation": (codec("pipeline.ActuatorControls", NAMES), _scalars(25)),
        "/markers": (codec("pipeline.MarkerPositions", NAMES), _points(25)),
        "/maps": (codec("pipeline.StrainMap", NAMES, (4, 6)),
                  np.random.default_rng(4).integers(0, 65535, size=(25, K, 4, 6), dtype=np.uint16)),
    }
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start(profile="", library="test")
    for topic, (c, values) in channels.items():
        schema_id = writer.register_schema(c.schema, SCHEMA_ENCODING, c.schema_data())
        channel_id = writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        for i, raw in enumerate(c.encode(values, topic)):
            writer.add_message(channel_id, log_time=i * 10_000_000, data=raw.tobytes(), publish_time=i * 10_000_000)
    writer.finish()

    buf.seek(0)
    seen: dict[str, list] = {topic: [] for topic in channels}
    for schema, channel, _, msg in make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        assert schema.name == channels[channel.topic][0].schema
        seen[channel.topic].append(msg)
    for topic, (c, values) in channels.items():
        assert len(seen[topic]) == len(values)
        if c.value == "scalar":
            got = np.array([[getattr(m, f) for f in c.field_names] for m in seen[topic]])
        elif c.value == "vector3":
            got = np.array([[[getattr(m, f).x, getattr(m, f).y, getattr(m, f).z] for f in c.field_names]
                            for m in seen[topic]])
        else:
            got = np.array([[np.frombuffer(getattr(m, f), dtype="<u2").reshape(4, 6) for f in c.field_names]
                            for m in seen[topic]])
        assert np.array_equal(got, values, equal_nan=True), topic


# --- the same contract as the JSON form ----------------------------------------------------


def test_a_point_with_a_nan_x_is_missing_as_in_json():
    names = ("a", "b")
    v = np.array([[[np.nan, 1.0, 2.0], [0.1, 0.2, 0.3]]])
    t = np.zeros(1, dtype=np.int64)
    json_form = Channel("/m", "pipeline.MarkerPositions", names, "m", t, v)
    via_json = Channel.decode("/m", "pipeline.MarkerPositions", json_form.channel_metadata(), t, json_form.encode())
    c = codec("pipeline.MarkerPositions", names)
    via_protobuf = c.decode(c.encode(v))
    assert np.isnan(via_protobuf[0, 0]).all()
    assert np.array_equal(via_protobuf, via_json.values, equal_nan=True)
    with pytest.raises(PipelineError, match=r"channel /m: frame 0: point 'b' is partly NaN") as err:
        c.encode(np.array([[[0.0, 1.0, 2.0], [0.1, np.nan, 0.3]]]), "/m")
    _one_line(err)


def test_values_the_schema_forbids_are_refused_on_write():
    q = codec("pipeline.GeneralizedCoordinates", NAMES)  # its schema has no null
    v = np.random.default_rng(5).normal(size=(6, K))
    v[4, 22] = np.nan
    with pytest.raises(PipelineError, match=r"channel /q: frame 4: value 'a b' is NaN, pipeline.GeneralizedCoordinates "
                                            r"does not allow null") as err:
        q.encode(v, "/q")
    _one_line(err)
    a = codec("pipeline.ActuatorControls", NAMES)
    v[3, 1] = -np.inf
    with pytest.raises(PipelineError, match=r"channel /a: frame 3: value 'muscle_1' is infinite"):
        a.encode(v, "/a")


_A, _M, _S = "pipeline.ActuatorControls", "pipeline.MarkerPositions", "pipeline.StrainMap"


@pytest.mark.parametrize("schema, shape, values, why", [
    (_A, None, np.zeros((3, K - 1)), rf"values of shape \(3, 24\), {_A} needs \(n, 25\)"),
    (_A, None, np.zeros(K), rf"values of shape \(25,\), {_A} needs \(n, 25\)"),
    (_M, None, np.zeros((3, K)), rf"values of shape \(3, 25\), {_M} needs \(n, 25, 3\)"),
    (_M, None, np.zeros((3, K, 2)), rf"values of shape \(3, 25, 2\), {_M} needs \(n, 25, 3\)"),
    (_S, (4, 6), np.zeros((3, K, 6, 4), dtype=np.uint16), rf"values of shape \(3, 25, 6, 4\), {_S} needs \(n, 25, 4, 6\)"),
    (_S, (4, 6), np.zeros((3, K, 4, 6)), rf"grid values of dtype float64, {_S} needs quantised uint16"),
    (_S, (4, 6), np.full((3, K, 4, 6), -1), r"grid values -1..-1 outside what uint16 holds"),
    (_A, None, np.zeros((3, K), dtype=complex), rf"values of dtype complex128, {_A} needs real numbers"),
])
def test_wrong_values_are_refused_on_write(schema, shape, values, why):
    with pytest.raises(PipelineError, match=r"channel /x: " + why) as err:
        codec(schema, NAMES, shape).encode(values, "/x")
    _one_line(err)


# --- corrupted messages --------------------------------------------------------------------


def test_a_changed_tag_byte_is_refused():
    c = codec("pipeline.ActuatorControls", NAMES)
    m = c.encode(_scalars(12))
    m[7, 15 * 9] ^= 0x08  # the first byte of field 16's two-byte tag (0x81 0x01): field 17's tag
    with pytest.raises(PipelineError, match=r"channel /rmr/activation: message 7 does not match its protobuf layout "
                                            r"of pipeline.ActuatorControls \(byte 135 is 0x89, the tag/length of "
                                            r"value 'muscle_15' is 0x81\)") as err:
        c.decode(m, "/rmr/activation")
    _one_line(err)
    m[9, 0] = 0x0A  # field 1 claims wire type LEN: the first bad message is still 7
    with pytest.raises(PipelineError, match=r"message 7 "):
        c.decode(m, "/rmr/activation")


def test_a_changed_length_is_refused():
    vc = codec("pipeline.MarkerPositions", NAMES)
    m = vc.encode(_points(6))
    m[4, 1] = 26  # the first point says 26 bytes
    with pytest.raises(PipelineError, match=r"channel /markers: message 4 does not match its protobuf layout .* value "
                                            r"'muscle_0'"):
        vc.decode(m, "/markers")
    m = vc.encode(_points(6))
    m[2, 2 + 9] = 0x19  # y's tag inside the first point says z
    with pytest.raises(PipelineError, match=r"message 2 does not match"):
        vc.decode(m, "/markers")

    gc = codec("pipeline.StrainMap", NAMES, (46, 37))
    m = gc.encode(np.zeros((3, K, 46, 37), dtype=np.uint16))
    m[1, 1] += 1  # the first grid's varint length (3404 -> 3405)
    with pytest.raises(PipelineError, match=r"channel /maps: message 1 does not match its protobuf layout"):
        gc.decode(m, "/maps")


def test_messages_of_the_wrong_length_are_refused():
    c = codec("pipeline.ActuatorControls", NAMES)
    messages = [row.tobytes() for row in c.encode(_scalars(8))]
    messages[6] = messages[6][:-1]
    with pytest.raises(PipelineError, match=r"channel /a: message 6 does not match its protobuf layout of "
                                            r"pipeline.ActuatorControls \(234 bytes, the layout has 235\)") as err:
        c.stack(messages, "/a")
    _one_line(err)
    with pytest.raises(PipelineError, match=r"channel /a: messages of shape \(8, 234\) and dtype uint8"):
        c.decode(np.zeros((8, c.message_size - 1), dtype=np.uint8), "/a")


def test_a_message_from_a_writer_that_omits_zeros_is_refused_not_misread():
    # A standard proto3 serializer leaves out fields equal to 0.0: valid protobuf, but not our
    # fixed layout, so decoding must say so rather than read shifted bytes.
    c = codec("pipeline.ActuatorControls", NAMES)
    cls = _message_class(c)
    v = np.random.default_rng(6).normal(size=K)
    v[0] = 0.0
    raw = cls(**dict(zip(c.field_names, v.tolist()))).SerializeToString()
    assert len(raw) == c.message_size - 9
    with pytest.raises(PipelineError, match=r"message 0 does not match its protobuf layout"):
        c.stack([raw], "/a")
    v[0] = 0.5
    raw = cls(**dict(zip(c.field_names, v.tolist()))).SerializeToString()
    assert np.array_equal(c.decode(c.stack([raw])), v[None])  # all fields set: the same bytes as ours
