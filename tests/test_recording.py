import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

import schemas
from pipeline.store.channel import Channel, schema_bytes
from pipeline.errors import PipelineError
from pipeline.recording import Provenance, Recording, append

from conftest import assert_one_line_error, make_signal_recording, run_cli


def _derived(topic, n, value, stage="test"):
    t = np.arange(n, dtype=np.int64) * 10_000_000
    return Channel(topic, "pipeline.GeneralizedCoordinates", ("a",), "rad", t, np.full((n, 1), value))


def _prov(stage, **params):
    return Provenance(stage, "1", params, "d" * 16, {"/signal": "x"}, {})


def test_create_read_and_info(tmp_path):
    rec = make_signal_recording(tmp_path / "r.mcap", n=50)
    again = Recording.open(tmp_path / "r.mcap")
    [info] = again.channels()
    assert (info.topic, info.schema, info.count, info.start_ns, info.end_ns) == (
        "/signal", "pipeline.GeneralizedCoordinates", 50, 0, 490_000_000)
    assert np.array_equal(again.read("/signal").values, rec.read("/signal").values)
    assert again.recording_metadata["dataset"] == "test"
    # zstd chunks of one channel each, protobuf frames: a file Foxglove and the mcap tooling
    # open as they are.
    with open(tmp_path / "r.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert all(len(c.message_index_offsets) == 1 for c in summary.chunk_indexes)
    assert {s.encoding for s in summary.schemas.values()} == {"protobuf"}
    assert {c.message_encoding for c in summary.channels.values()} == {"protobuf"}


def test_create_refuses_to_replace_a_recording(tmp_path):
    make_signal_recording(tmp_path / "r.mcap")
    before = (tmp_path / "r.mcap").read_bytes()
    with pytest.raises(PipelineError, match="recording exists"):
        make_signal_recording(tmp_path / "r.mcap", seed=3)
    assert (tmp_path / "r.mcap").read_bytes() == before


def test_append_keeps_raw_channels_byte_identical_and_replaces_own_outputs(tmp_path):
    rec = make_signal_recording(tmp_path / "r.mcap")
    raw_before = _chunks_of(tmp_path / "r.mcap", "/signal"), rec.info("/signal").digest
    rec = append(rec, [_derived("/d/one", 50, 1.0)], _prov("stage1", k=1))
    rec = append(rec, [_derived("/d/two", 50, 2.0)], _prov("stage2"))
    assert set(rec.topics) == {"/signal", "/d/one", "/d/two"}
    # Recomputing stage1 replaces its channel (here with another topic) and nothing else.
    rec = append(rec, [_derived("/d/one-bis", 50, 3.0)], _prov("stage1", k=2))
    assert set(rec.topics) == {"/signal", "/d/two", "/d/one-bis"}
    # The raw channel's chunks are copied, not re-encoded: the same compressed bytes.
    assert (_chunks_of(tmp_path / "r.mcap", "/signal"), rec.info("/signal").digest) == raw_before
    assert rec.provenance("stage1").params == {"k": 2}
    assert rec.provenance("stage1").outputs == {"/d/one-bis": rec.info("/d/one-bis").digest}
    assert rec.info("/d/two").stage == "stage2" and not rec.info("/d/two").raw


def _chunks_of(path, topic) -> list[bytes]:
    """The stored (compressed) bytes of a channel's chunks."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        [cid] = [c.id for c in summary.channels.values() if c.topic == topic]
        out = []
        for c in summary.chunk_indexes:
            if cid in c.message_index_offsets:
                f.seek(c.chunk_start_offset + c.chunk_length - c.compressed_size)
                out.append(f.read(c.compressed_size))
        return out


def test_attachments_are_kept_through_every_commit_and_read_by_other_tools(tmp_path):
    from pipeline.recording import stage_writer

    rec = make_signal_recording(tmp_path / "r.mcap")
    model = b"<OpenSimDocument>" + bytes(range(256)) * 100 + b"</OpenSimDocument>"
    with stage_writer(rec, "model") as w:
        w.attach("model.osim", "application/xml", model, 5)
        rec = w.commit(_prov("model"))
    rec = append(rec, [_derived("/d/one", 50, 1.0)], _prov("stage1"))  # a later commit copies it
    again = Recording.open(tmp_path / "r.mcap")
    assert again.attachments == ("model.osim",)
    a = again.attachment("model.osim")
    assert (a.data, a.media_type, a.log_time) == (model, "application/xml", 5)
    with open(tmp_path / "r.mcap", "rb") as f:  # the reference reader finds it too
        [other] = list(make_reader(f).iter_attachments())
    assert other.data == model and other.name == "model.osim"
    with stage_writer(again, "model") as w:  # replaced by name, never duplicated
        w.attach("model.osim", "application/xml", b"<new/>")
        again = w.commit(_prov("model"))
    assert again.attachments == ("model.osim",) and again.attachment("model.osim").data == b"<new/>"
    with pytest.raises(PipelineError, match="no attachment 'other.osim'"):
        again.attachment("other.osim")


def test_a_stage_cannot_overwrite_a_raw_channel(tmp_path):
    rec = make_signal_recording(tmp_path / "r.mcap")
    before = (tmp_path / "r.mcap").read_bytes()
    with pytest.raises(PipelineError, match="may not write channel /signal, owned by ingest.test"):
        append(rec, [_derived("/signal", 50, 0.0)], _prov("evil"))
    assert (tmp_path / "r.mcap").read_bytes() == before


def test_append_refuses_a_snapshot_that_changed_on_disk(tmp_path):
    rec = make_signal_recording(tmp_path / "r.mcap")
    append(rec, [_derived("/d/one", 50, 1.0)], _prov("stage1"))
    with pytest.raises(PipelineError, match="changed on disk"):
        append(rec, [_derived("/d/two", 50, 1.0)], _prov("stage2"))


def test_provenance_is_stored_in_mcap_metadata_records(tmp_path):
    rec = make_signal_recording(tmp_path / "r.mcap")
    append(rec, [_derived("/d/one", 50, 1.0)], _prov("stage1", k=1))
    with open(tmp_path / "r.mcap", "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    prov = records["provenance/stage1"]
    assert prov["stage"] == "stage1" and prov["code_version"] == "1" and prov["params_digest"] == "d" * 16
    assert json.loads(prov["params"]) == {"k": 1}
    assert json.loads(prov["inputs"]) == {"/signal": "x"}


def _write_raw_mcap(path, messages, schema=None):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("pipeline.GeneralizedCoordinates", "jsonschema",
                                schema if schema is not None else schema_bytes("pipeline.GeneralizedCoordinates", ("a",), ("rad",)))
        cid = w.register_channel("/q", "json", sid, {"names": '["a"]', "units": '["rad"]', "role": "raw"})
        for i, m in enumerate(messages):
            w.add_message(cid, log_time=i, data=m, publish_time=i)
        w.finish()


def test_schema_is_checked_on_read(tmp_path):
    _write_raw_mcap(tmp_path / "bad.mcap", [b'{"a": 1.0}', b'{"a": null}'])
    rec = Recording.open(tmp_path / "bad.mcap")
    with pytest.raises(PipelineError, match=r"bad.mcap: channel /q: message 1 violates schema"):
        rec.read("/q")
    result = run_cli("export", str(tmp_path / "bad.mcap"), "--channel", "/q", "--out", str(tmp_path / "q.csv"))
    assert_one_line_error(result, "bad.mcap", "/q", "message 1")
    assert not (tmp_path / "q.csv").exists()


def test_stored_schema_must_match_the_channel(tmp_path):
    _write_raw_mcap(tmp_path / "ok.mcap", [b'{"a": 1.0}'])
    assert Recording.open(tmp_path / "ok.mcap").read("/q").values.tolist() == [[1.0]]
    # Names and units are part of the stored schema, so Foxglove sees the fields.
    stored = json.loads(schema_bytes("pipeline.GeneralizedCoordinates", ("a",), ("rad",)))
    assert stored["required"] == ["a"] and stored["properties"]["a"]["x-unit"] == "rad"
    _write_raw_mcap(tmp_path / "generic.mcap", [b'{"a": 1.0}'], schema=schemas.load_bytes("pipeline.GeneralizedCoordinates"))
    with pytest.raises(PipelineError, match="stored schema pipeline.GeneralizedCoordinates differs"):
        Recording.open(tmp_path / "generic.mcap").read("/q")


@pytest.mark.parametrize("content, why", [
    (b"not an mcap at all", "not an MCAP file"),
    (None, "truncated MCAP file"),
])
def test_non_mcap_and_truncated_files_are_one_line_errors(tmp_path, content, why):
    make_signal_recording(tmp_path / "good.mcap", n=500)
    data = (tmp_path / "good.mcap").read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content if content is not None else data[: len(data) // 2])
    with pytest.raises(PipelineError, match=why):
        Recording.open(bad)
    assert_one_line_error(run_cli("info", str(bad)), str(bad), why)


def test_corrupted_chunk_is_detected(tmp_path):
    make_signal_recording(tmp_path / "r.mcap", n=500)
    data = bytearray((tmp_path / "r.mcap").read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the compressed chunk
    (tmp_path / "r.mcap").write_bytes(bytes(data))
    with pytest.raises(PipelineError, match="corrupt or truncated|violates"):
        rec = Recording.open(tmp_path / "r.mcap")
        rec.read("/signal")


WRITER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    from pipeline.recording import Recording, append, Provenance
    from pipeline.store.channel import Channel
    rec = Recording.open({path!r})
    n = 100_000
    ch = Channel("/big", "pipeline.GeneralizedCoordinates", ("a", "b", "c"), "rad",
                 np.arange(n, dtype=np.int64), np.random.default_rng(0).normal(size=(n, 3)))
    print("start", flush=True)
    append(rec, [ch], Provenance("big", "1", {{}}, "0" * 16, {{}}, {{}}))
    print("done", flush=True)
""")


@pytest.mark.slow
def test_sigkill_during_a_write_leaves_the_previous_recording_intact(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    before = path.read_bytes()
    script = WRITER.format(tests=os.path.dirname(__file__), path=str(path))

    def start():
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "start"
        return proc

    # How long an uninterrupted append takes, so that kills land all over it.
    t0 = time.perf_counter()
    proc = start()
    proc.wait(timeout=120)
    full = time.perf_counter() - t0
    assert proc.returncode == 0
    completed = path.read_bytes()
    assert "/big" in Recording.open(path).topics

    rng = random.Random(7)
    outcomes = {"old": 0, "new": 0}
    for _ in range(8):
        path.write_bytes(before)
        proc = start()
        time.sleep(rng.uniform(0.0, full * 0.9))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        now = path.read_bytes()
        if now == before:
            outcomes["old"] += 1
        else:
            assert now == completed  # the rename is the only way the file can change
            outcomes["new"] += 1
        rec = Recording.open(path)  # readable either way
        assert np.isfinite(rec.read("/signal").values).all()
        leftovers = [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")]
        # A dead writer may leave its temporary file; the next writer clears it.
        if leftovers:
            append(Recording.open(path), [_derived("/d/x", 3, 0.0)], _prov("cleanup"))
            assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert outcomes["old"] >= 1, outcomes  # at least one kill really hit a write in progress


LEGACY = os.path.join(os.path.dirname(__file__), "data", "recording-v1.mcap")  # written by the JSON-era store


def test_a_recording_of_the_json_era_opens_and_takes_new_stages(tmp_path):
    import shutil

    path = tmp_path / "v1.mcap"
    shutil.copy(LEGACY, path)
    rec = Recording.open(path)
    assert set(rec.topics) == {"/signal", "/d/one"}
    digest = rec.info("/signal").digest
    signal = rec.read("/signal")  # checked against the digest that era stored
    assert np.allclose(signal.values[:, 0], np.sin(signal.time))
    rec = append(rec, [_derived("/d/two", 40, 2.0)], _prov("stage2"))
    # Its channels move into chunks of their own, messages (JSON) and digests unchanged.
    assert rec.info("/signal").digest == digest and rec.provenance("stage1").params == {"k": 1}
    assert np.array_equal(rec.read("/signal").values, signal.values)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert all(len(c.message_index_offsets) == 1 for c in summary.chunk_indexes)
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert encodings == {"/signal": "json", "/d/one": "json", "/d/two": "protobuf"}


def test_reading_a_window_reads_only_its_chunks(tmp_path, monkeypatch):
    from pipeline.store import mcap_io

    monkeypatch.setattr(mcap_io, "CHUNK_BYTES", 4096)  # ~100 frames a chunk
    rec = make_signal_recording(tmp_path / "r.mcap", n=5000)
    whole = rec.read("/signal")
    decompressed = []
    real = mcap_io.FileReader._chunk_messages
    monkeypatch.setattr(mcap_io.FileReader, "_chunk_messages",
                        lambda self, ref, cid: decompressed.append(ref) or real(self, ref, cid))
    part = Recording.open(tmp_path / "r.mcap").read("/signal", 10_000_000_000, 12_000_000_000)
    assert np.array_equal(part.log_time_ns, whole.log_time_ns[1000:1200])
    assert np.array_equal(part.values, whole.values[1000:1200])
    assert 2 <= len(decompressed) <= 4  # of ~50 chunks


def test_a_channel_altered_outside_the_pipeline_is_refused(tmp_path):
    import io
    import struct

    from mcap.writer import Writer as McapWriter

    make_signal_recording(tmp_path / "r.mcap", n=100)
    # A well-formed file (valid chunks and CRCs, same schemas and metadata) with one value
    # changed, as another tool would write it: only the stored digest can tell.
    with open(tmp_path / "r.mcap", "rb") as f:
        src = make_reader(f)
        summary = src.get_summary()
        out = io.BytesIO()
        w = McapWriter(out)
        w.start(profile="shoulder-strain-pipeline", library="test")
        for s in summary.schemas.values():
            w.register_schema(s.name, s.encoding, s.data)
        for c in summary.channels.values():
            w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata)
        for _, ch, m in src.iter_messages():
            data = m.data if m.sequence != 7 else m.data[:1] + struct.pack("<d", 123.0) + m.data[9:]
            w.add_message(ch.id, m.log_time, data, m.publish_time, m.sequence)
        for meta in src.iter_metadata():
            w.add_metadata(meta.name, meta.metadata)
        w.finish()
    (tmp_path / "edited.mcap").write_bytes(out.getvalue())
    rec = Recording.open(tmp_path / "edited.mcap")
    assert rec.read("/signal", 0, 50_000_000).values.shape == (5, 2)  # a window is not checked whole
    with pytest.raises(PipelineError, match="edited.mcap: channel /signal: content differs from its stored digest"):
        rec.read("/signal")


def test_a_damaged_compressed_chunk_is_a_one_line_error(tmp_path):
    make_signal_recording(tmp_path / "r.mcap", n=3000)
    data = bytearray((tmp_path / "r.mcap").read_bytes())
    with open(tmp_path / "r.mcap", "rb") as f:
        [chunk] = make_reader(f).get_summary().chunk_indexes
    data[chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size + 20] ^= 0xFF  # inside the zstd frame
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    result = run_cli("export", str(tmp_path / "bad.mcap"), "--channel", "/signal", "--out", str(tmp_path / "s.csv"))
    assert_one_line_error(result, "bad.mcap", "/signal", "does not decompress")
    assert not (tmp_path / "s.csv").exists()


def _protobuf_journal(path, blocks=4, per_block=200):
    """A live journal as a writer on :class:`pipeline.store.mcap_io.FileWriter` leaves it: schema,
    channel and metadata records first, then a zstd chunk of protobuf frames per flush, no
    summary. Returns the channel and the file offset after each chunk."""
    from pipeline.store import encoding, mcap_io
    from pipeline.recording import PROFILE, RECORDING_META

    n = blocks * per_block
    ch = Channel("/robot/joint_position", "pipeline.GeneralizedCoordinates", tuple(f"A{i}" for i in range(1, 8)), "rad",
                 np.arange(n, dtype=np.int64) * 5_000_000, np.random.default_rng(4).normal(size=(n, 7)),
                 {"sample_rate_hz": "200"})
    codec = encoding.codec(ch.schema, ch.names)
    messages = codec.encode(ch.values, ch.topic)
    ends = []
    with open(path, "wb") as f:
        w = mcap_io.FileWriter(f, PROFILE)
        w.add_schema(1, ch.schema, encoding.SCHEMA_ENCODING, codec.schema_data())
        w.add_channel(1, ch.topic, encoding.MESSAGE_ENCODING, 1, {**ch.channel_metadata(), "stage": "ingest.live",
                                                                  "role": "raw"})
        w.add_metadata(RECORDING_META, {"dataset": "robot", "trial": "journal"})
        w.add_metadata("live", {"source": "replay:test", "params": "{}"})
        for a in range(0, n, per_block):
            w.write_messages(1, ch.log_time_ns[a:a + per_block], messages[a:a + per_block], a)
            f.flush()
            ends.append(f.tell())
    return ch, ends


@pytest.mark.parametrize("cut", ["mid-chunk", "mid-message-index"])
def test_a_killed_protobuf_journal_reads_back_its_complete_chunks(tmp_path, cut):
    path = tmp_path / "live.mcap"
    ch, ends = _protobuf_journal(path)
    data = path.read_bytes()
    # Killed while writing the third chunk: in its compressed payload, or just after the chunk
    # record, in its message index (the chunk itself is then complete).
    third = ends[2] - ends[1]
    keep = ends[1] + third // 2 if cut == "mid-chunk" else ends[2] - 5
    path.write_bytes(data[:keep])
    with pytest.raises(PipelineError, match="truncated MCAP file"):
        Recording.open(path)
    rec = Recording.open(path, recover=True)
    assert rec.truncated
    assert rec.recording_metadata["trial"] == "journal" and rec.metadata["live"]["source"] == "replay:test"
    whole = 2 if cut == "mid-chunk" else 3
    got = rec.read(ch.topic)
    assert rec.info(ch.topic).count == len(got) == whole * 200
    assert np.array_equal(got.log_time_ns, ch.log_time_ns[:whole * 200])
    assert np.array_equal(got.values, ch.values[:whole * 200])
    assert (got.names, got.units, got.attrs["sample_rate_hz"]) == (ch.names, ch.units, "200")
    # A time window of it, as a stage reads one.
    window = rec.read(ch.topic, 100 * 5_000_000, 300 * 5_000_000)
    assert np.array_equal(window.values, ch.values[100:300])


@pytest.mark.slow
def test_pipeline_recover_finishes_a_killed_protobuf_journal(tmp_path):
    path = tmp_path / "live.mcap"
    ch, ends = _protobuf_journal(path)
    data = path.read_bytes()
    path.write_bytes(data[:ends[2] + (ends[3] - ends[2]) // 2])
    result = run_cli("recover", str(path))
    assert result.returncode == 0, result.stderr
    rec = Recording.open(path)
    assert not rec.truncated and "interrupted" in rec.metadata["live"]
    got = rec.read(ch.topic)
    assert np.array_equal(got.values, ch.values[:600]) and np.array_equal(got.log_time_ns, ch.log_time_ns[:600])


def test_the_recording_api_is_one_module():
    """pipeline.recording is the store's one API: what other modules import from it is there,
    the same objects its parts define (one decode counter, one Provenance)."""
    from pipeline.store import provenance
    from pipeline import recording
    from pipeline.recording import layout, snapshot, writer

    for name in ("Recording", "Provenance", "create", "append", "stage_writer", "own_attrs", "PROFILE",
                 "PROVENANCE_PREFIX", "RECORDING_META", "DECODES", "MAGIC", "ChannelInfo", "StageWriter"):
        assert hasattr(recording, name), name
    assert recording.DECODES is snapshot.DECODES and recording.Provenance is provenance.Provenance
    assert recording.Recording is snapshot.Recording and recording.stage_writer is writer.stage_writer
    assert recording.own_attrs({"a": "1", "stage": "s", "role": "raw"}) == {"a": "1"} and layout.OWNER_ATTRS == ("stage", "role")
