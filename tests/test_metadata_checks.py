"""Crafted recordings (a valid MCAP file whose metadata, chunks or length were edited outside the
pipeline) are refused when they are opened or verified: one PipelineError naming the file and the
metadata key, record or chunk, never a RecursionError or JSONDecodeError in a stage later, and a
`pipeline recover` that refuses changes nothing."""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.store.channel import Channel
from pipeline.live import journal
from pipeline.store.mcap_io import FileReader, FileWriter
from pipeline.store.provenance import Provenance
from pipeline.recording import Recording, create, layout

from conftest import refused

DEEP = "[" * 100000 + "]" * 100000
Edit = Callable[[dict[str, dict[str, str]], dict[str, dict[str, str]]], None]


def two_channels(path: Path, n: int = 40) -> Path:
    """A raw recording of two small channels, written by the project's writer."""
    t = np.round(np.arange(n) / 100.0 * 1e9).astype(np.int64)
    rng = np.random.default_rng(1)
    chans = [Channel(topic, "pipeline.GeneralizedCoordinates", ("a", "b"), ("rad", "m"), t, rng.normal(size=(n, 2)),
                     {"sample_rate_hz": "100"}) for topic in ("/one", "/two")]
    meta = {"recording": {"dataset": "test", "trial": "t", "ik_marker_weights": '{"a": 1.0, "b": 0.5}',
                          "marker_rate_hz": "100", "phase_peak_s": "1.5"}}
    create(path, chans, meta, Provenance("ingest.test", "1", {}, "0" * 16, {}, {})).close()
    return path


def crafted(src: Path, dst: Path, edit: Edit) -> Path:
    """``src`` written again through FileWriter (valid CRCs, its chunks copied), ``edit``
    changing its metadata records and channels' metadata in place."""
    with open(src, "rb") as f:
        r = FileReader(f)
        records = {k: dict(v) for k, v in r.metadata.items()}
        channels = {c.topic: dict(c.metadata) for c in r.channels.values()}
        edit(records, channels)
        out = io.BytesIO()
        w = FileWriter(out, layout.PROFILE)
        for s in r.schemas.values():
            w.add_schema(s.id, s.name, s.encoding, s.data)
        for c in r.channels.values():
            w.add_channel(c.id, c.topic, c.message_encoding, c.schema_id, channels[c.topic])
        for ref in r.chunks:
            w.copy_chunk(r.raw_chunk(ref), ref)
        for cid, n in r.counts.items():
            w.add_count(cid, n)
        for name in sorted(records):
            w.add_metadata(name, records[name])
        w.finish()
    dst.write_bytes(out.getvalue())
    return dst


def key(record: str, name: str, value: str) -> Edit:
    return lambda records, channels: records.setdefault(record, {}).__setitem__(name, value)


def channel(topic: str, **values: str) -> Edit:
    return lambda records, channels: channels[topic].update(values)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return two_channels(tmp_path_factory.mktemp("good") / "r.mcap")


CASES = [
    (key("recording", "ik_marker_weights", "{bad json"), "metadata recording.ik_marker_weights is not valid JSON"),
    (key("recording", "ik_marker_weights", "[1, 2]"), "metadata recording.ik_marker_weights is not a JSON object"),
    (key("recording", "ik_marker_weights", '{"a": "x"}'), "recording.ik_marker_weights gives marker 'a' the weight"),
    (key("recording", "ik_marker_weights", '{"a": NaN}'), "recording.ik_marker_weights is not valid JSON (NaN"),
    (key("recording", "ik_marker_weights", '{"a": -1}'), "recording.ik_marker_weights gives marker 'a' the weight -1"),
    (key("recording", "ik_marker_weights", '{"a": 0}'), "recording.ik_marker_weights gives marker 'a' the weight 0"),
    (key("recording", "ik_marker_weights", DEEP), "recording.ik_marker_weights is nested deeper than"),
    (key("recording", "session", "{bad"), "metadata recording.session is not valid JSON"),
    (key("recording", "session", "[1, 2]"), "metadata recording.session is not a JSON object"),
    (key("recording", "session", DEEP), "metadata recording.session is nested deeper than"),
    (key("recording", "marker_rate_hz", "abc"), "metadata recording.marker_rate_hz 'abc' is not a rate"),
    (key("recording", "marker_rate_hz", "1e-300"), "metadata recording.marker_rate_hz '1e-300' is not a rate"),
    (key("recording", "phase_peak_s", "x"), "metadata recording.phase_peak_s 'x' is not a number"),
    (key("recording", "epoch_ns", "-5"), "metadata recording.epoch_ns '-5' is not a time in ns"),
    (key("recording", "epoch_ns", "1.7e18"), "metadata recording.epoch_ns '1.7e18' is not a time in ns"),
    (key("recording", "epoch_ns", "9" * 19), "metadata recording.epoch_ns '9999999999999999999' is not a time in ns"),
    (key("recording", "start_stamp_ns", "x"), "metadata recording.start_stamp_ns 'x' is not a time in ns"),
    (key("live", "params", "[1]"), "metadata live.params is not a JSON object"),
    (key("live", "params", "{bad"), "metadata live.params is not valid JSON"),
    (channel("/one", names=DEEP), "channel /one: metadata names is nested deeper than"),
    (channel("/one", names='["a"]'), "channel /one: metadata units: 2 units for 1 names"),
    (channel("/one", names='["a"]', units='["m"]'), "channel /one: metadata names (1) do not match the fields"),
    (channel("/one", units='["m"]'), "channel /one: metadata units: 1 units for 2 names"),
    (channel("/one", sample_rate_hz="1e-300"), "channel /one: metadata sample_rate_hz '1e-300' is not a rate"),
    (channel("/one", sample_rate_hz="1e308"), "channel /one: metadata sample_rate_hz '1e308' is not a rate"),
]


@pytest.mark.parametrize("edit, why", CASES, ids=[why for _, why in CASES])
def test_crafted_metadata_is_refused_at_open_naming_the_file_and_key(good, tmp_path, edit, why):
    bad = crafted(good, tmp_path / "bad.mcap", edit)
    refused(Recording.open, bad, why)
    refused(lambda p: Recording.open(p, recover=True), bad, why)


def test_the_recording_opens_as_written(good, tmp_path):
    with Recording.open(crafted(good, tmp_path / "same.mcap", lambda records, channels: None)) as rec:
        rec.verify()
        assert rec.recording_metadata["marker_rate_hz"] == "100"


def test_a_changed_byte_of_a_metadata_record_is_refused_by_its_digest(good, tmp_path):
    data = good.read_bytes()
    at = data.index(b"1.5")  # phase_peak_s: still a number, so only the digest tells
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:at] + b"7.5" + data[at + 3:])
    refused(Recording.open, bad, "metadata record recording differs from its stored digest")


def test_a_file_without_metadata_digests_still_opens(good, tmp_path):
    def drop(records, channels):
        records[layout.DIGESTS_META].pop("metadata")
        records["recording"]["phase_peak_s"] = "7.5"  # unchecked: an earlier version's file

    with Recording.open(crafted(good, tmp_path / "old.mcap", drop)) as rec:
        assert rec.recording_metadata["phase_peak_s"] == "7.5"


def test_a_file_appended_to_itself_is_refused(good, tmp_path):
    bad = tmp_path / "twice.mcap"
    bad.write_bytes(good.read_bytes() * 2)
    refused(Recording.open, bad, "bytes after the file's end")


def test_a_chunk_that_is_not_the_one_its_index_describes_is_refused_by_verify(good, tmp_path):
    with open(good, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(good.read_bytes())
    at = chunk.chunk_start_offset + 9  # the chunk record's message_start_time (no CRC covers it)
    struct.pack_into("<Q", data, at, chunk.message_start_time + 1)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    refused(lambda p: Recording.open(p).verify(), bad, f"chunk at offset {chunk.chunk_start_offset} is not the chunk")


def _library_copy(good: Path, bad: Path, data_of=lambda k, data: data, more=None) -> None:
    """``good`` written again by the mcap library's writer (which shares chunks between channels:
    such a file is read whole), message ``k``'s bytes as ``data_of(k, data)`` gives them and
    ``more(writer)`` adding what it will before the file is finished."""
    with open(good, "rb") as f, open(bad, "wb") as o:
        r = make_reader(f)
        w = Writer(o, compression=CompressionType.ZSTD)
        w.start(profile=layout.PROFILE, library="test")
        ids: dict[int, int] = {}
        for k, (schema, chan, msg) in enumerate(r.iter_messages(log_time_order=False)):
            if chan.id not in ids:
                ids[chan.id] = w.register_channel(chan.topic, chan.message_encoding,
                                                  w.register_schema(schema.name, schema.encoding, schema.data),
                                                  dict(chan.metadata))
            w.add_message(ids[chan.id], msg.log_time, data_of(k, msg.data), msg.publish_time, msg.sequence)
        if more is not None:
            more(w)
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()


def test_messages_changed_in_a_file_read_front_to_back_are_refused_by_verify(good, tmp_path):
    """The mcap library's writer shares chunks between channels: such a file is read whole."""
    bad = tmp_path / "bad.mcap"
    _library_copy(good, bad, lambda k, data: data if k != 5 else data[:-1] + bytes([data[-1] ^ 1]))
    # Already when it is opened: a stage reading other channels would otherwise commit on it.
    refused(Recording.open, bad, "content differs from its stored digest")


@pytest.mark.parametrize("live", [{"params": "[1]", "code_version": "x"}, {}], ids=["params-list", "empty"])
def test_recover_of_a_recording_that_is_no_journal_changes_nothing(good, tmp_path, live):
    path = crafted(good, tmp_path / "r.mcap", key("live", "params", live["params"]) if live else
                   (lambda records, channels: records.__setitem__("live", {})))
    before = path.read_bytes()
    message = refused(lambda p: journal.finish(p, "x", json.loads(live.get("params", "{}")), "0"), path)
    assert ".partial" not in message
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]


def test_a_provenance_record_nested_too_deeply_is_refused(good, tmp_path):
    bad = crafted(good, tmp_path / "bad.mcap", key("provenance/ingest.test", "params", "[" * 100000 + "]" * 100000))
    refused(Recording.open, bad, "metadata provenance/ingest.test: params is nested too deeply")


def test_a_channel_added_outside_the_pipeline_is_refused(good, tmp_path):
    # A recording's every channel has its digest beside the others; one without was put in by
    # something else (here the mcap library's writer, copying the file and adding a channel).
    bad = tmp_path / "bad.mcap"

    def extra_channel(w) -> None:
        extra = w.register_channel("/extra/json", "json", w.register_schema("extra", "jsonschema", b'{"type": "object"}'))
        w.add_message(extra, 0, b"[1, 2, 3]", 0, 0)

    _library_copy(good, bad, more=extra_channel)
    refused(Recording.open, bad, "channel /extra/json has no stored digest: the pipeline did not write it")
