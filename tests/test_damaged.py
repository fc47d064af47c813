"""Damaged recordings and ROS 2 bags, as a hostile tester makes them (cut at a byte, a byte
flipped inside a chunk's compressed payload or in the summary, the footer removed, bad
provenance JSON, a model_file leaving the dataset, NaN or infinity in a message, a FIFO): every
command gives one line naming the file (and where: a chunk by its offset, a bag's topic and
message), exit code 2, no traceback, and leaves the file as it was."""

from __future__ import annotations

import io
import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from pipeline.models import data, model_input
from pipeline.store import mcap_scan
from pipeline.store.channel import schema_bytes
from pipeline.errors import PipelineError
from pipeline.live.ros2_messages import DecodeError, Ros2Decoder, Ros2Encoder
from pipeline.store.mcap_io import FileReader, FileWriter
from pipeline.store.provenance import Provenance
from pipeline.recording import Recording, append, layout
from pipeline.sources import ros2

from conftest import assert_one_line_error, make_signal_recording, run_cli

WRENCH = "/lbr/force_torque_broadcaster/wrench"


# --- damaged files, made from good ones ---------------------------------------------------------


def rewrite(src: Path, dst: Path, *, metadata=None, schema_of=None, messages=None) -> Path:
    """``src`` written again through FileWriter (valid CRCs, so only the content is wrong):
    ``metadata`` edits the records, ``schema_of`` {topic: other topic} gives a channel another's
    schema, ``messages`` {topic: fn(times, data) -> (times, data)} rewrites a channel's messages."""
    with open(src, "rb") as f:
        r = FileReader(f)
        meta = {k: dict(v) for k, v in r.metadata.items()}
        if metadata:
            metadata(meta)
        by_topic = {c.topic: c for c in r.channels.values()}
        out = io.BytesIO()
        w = FileWriter(out, layout.PROFILE)
        for s in r.schemas.values():
            w.add_schema(s.id, s.name, s.encoding, s.data)
        for c in r.channels.values():
            w.add_channel(c.id, c.topic, c.message_encoding, by_topic[(schema_of or {}).get(c.topic, c.topic)].schema_id,
                          c.metadata)
        changed = {by_topic[t].id: fn for t, fn in (messages or {}).items()}
        for ref in r.chunks:
            if ref.channels[0] not in changed:
                w.copy_chunk(r.raw_chunk(ref), ref)
        for cid, n in r.counts.items():
            if cid in changed:
                w.write_messages(cid, *changed[cid](*r.messages(cid)))
            else:
                w.add_count(cid, n)
        for name in sorted(meta):
            w.add_metadata(name, meta[name])
        w.finish()
    dst.write_bytes(out.getvalue())
    return dst


def chunk_payload_offset(path: Path, topic: str | None = None) -> tuple[int, int]:
    """(the chunk's offset, a byte inside its compressed payload) of the first chunk (of
    ``topic``'s messages), found through the summary's chunk index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ids = {c.id for c in summary.channels.values() if topic is None or c.topic == topic}
    c = next(c for c in summary.chunk_indexes if ids & set(c.message_index_offsets))
    return c.chunk_start_offset, c.chunk_start_offset + c.chunk_length - c.compressed_size + c.compressed_size // 2


def flipped(src: Path, dst: Path, at: int) -> Path:
    raw = bytearray(src.read_bytes())
    raw[at] ^= 0x20
    dst.write_bytes(bytes(raw))
    return dst


def summary_start(path: Path) -> int:
    raw = path.read_bytes()
    return struct.unpack_from("<Q", raw, len(raw) - 8 - 29 + 9)[0]


def _set_float(index: int, value: float):
    def edit(times, messages):
        messages = messages.copy()
        messages[index, 1:9] = np.frombuffer(struct.pack("<d", value), np.uint8)  # the first value, after its tag
        return times, messages
    return edit


@pytest.fixture(scope="module")
def abd01(tmp_path_factory, data_root) -> Path:
    from pipeline.sources import seth2019

    return seth2019.ingest("ABD01", tmp_path_factory.mktemp("damaged-abd01"))[0]


def _damaged(kind: str, good: Path, folder: Path) -> tuple[Path, list[str]]:
    """A damaged copy of ``good`` and what its error must name."""
    bad = folder / f"{kind}.mcap"
    raw = good.read_bytes()
    if kind == "truncated":
        bad.write_bytes(raw[:int(len(raw) * 0.61)])
        return bad, ["truncated MCAP file"]
    if kind == "no-footer":
        bad.write_bytes(raw[:-(8 + 29)])
        return bad, ["truncated MCAP file"]
    if kind == "chunk":
        offset, at = chunk_payload_offset(good, "/markers")
        return flipped(good, bad, at), ["/markers", f"chunk at offset {offset} "]
    if kind == "summary":
        return flipped(good, bad, summary_start(good) + 40), []  # then read front to back, or refused
    if kind == "provenance":
        def edit(meta):
            meta["provenance/ingest.seth2019"]["params"] = "{bad"
        return rewrite(good, bad, metadata=edit), ["metadata provenance/ingest.seth2019", "params is not valid JSON"]
    if kind == "model-file":
        def edit(meta):
            meta["recording"]["model_file"] = "../../../etc/passwd"
        return rewrite(good, bad, metadata=edit), ["recording.model_file", "'../../../etc/passwd'", "not a path inside"]
    if kind == "nan":
        return rewrite(good, bad, messages={"/reference/ik": _set_float(5, float("nan"))}), \
            ["/reference/ik", "message 5", "NaN", "does not allow null"]
    if kind == "inf":
        return rewrite(good, bad, messages={"/reference/ik": _set_float(7, 1e999)}), \
            ["/reference/ik", "message 7", "infinite"]
    raise AssertionError(kind)


DAMAGES = ["truncated", "no-footer", "chunk", "summary", "provenance", "model-file", "nan", "inf"]


@pytest.mark.parametrize("kind", DAMAGES)
def test_a_damaged_recording_is_one_line_for_info_and_export(abd01, tmp_path, kind):
    bad, names = _damaged(kind, abd01, tmp_path)
    before = bad.read_bytes()
    channel = "/reference/ik" if kind in ("nan", "inf") else "/markers"
    commands = [("info", str(bad)), ("info", "--json", str(bad)),
                ("export", str(bad), "--channel", channel, "--out", str(tmp_path / "x.csv"))]
    for command in commands:
        result = run_cli(*command)
        if kind == "summary" or command[0] == "info" and kind in ("nan", "inf"):
            # A summary failing its CRC is passed over: the file is read front to back, its data
            # section sound. And info checks every chunk's CRC but decodes no message: values
            # are checked by the commands that read them.
            assert result.returncode == 0, result.stderr
            continue
        assert_one_line_error(result, str(bad), *names)
    assert bad.read_bytes() == before and (kind == "summary") == (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("kind", ["truncated", "chunk", "provenance", "model-file"])
def test_a_damaged_recording_is_one_line_for_run_view_and_recover(abd01, tmp_path, kind):
    bad, names = _damaged(kind, abd01, tmp_path)
    before = bad.read_bytes()
    assert_one_line_error(run_cli("run", str(bad), "--stage", "kinematics", "--frames", "5", "--no-view"), str(bad),
                          *names)
    if kind != "chunk":  # (view reads the kinematics only, which this recording lacks)
        assert_one_line_error(run_cli("view", str(bad), "--save", str(tmp_path / "x.rrd"), "--no-spawn"), str(bad),
                              *names)
    assert_one_line_error(run_cli("recover", str(bad)), str(bad))
    assert bad.read_bytes() == before and not (tmp_path / "x.rrd").exists()


def test_a_damaged_chunk_of_a_channel_the_command_does_not_read_is_named(abd01, tmp_path, capsys):
    """The kinematics read /markers only: a damaged /emg/raw chunk is still the file's damage, said
    before any stage runs on it, before a fresh stage is reported fresh, and before a view is
    written, naming the file, the chunk by its offset and its channel."""
    from pipeline.sources import seth2019

    from conftest import cli_error

    good = tmp_path / "good" / "ABD01.mcap"
    good.parent.mkdir()
    good.write_bytes(abd01.read_bytes())
    offset, at = chunk_payload_offset(good, "/emg/raw")
    bad = flipped(good, tmp_path / "bad.mcap", at)
    run = ("--stage", "kinematics", "--kinematics", "reference", "--no-view")
    line = cli_error(capsys, "run", str(bad), *run)
    # Said when the file is opened, not by the commit after the stage's work.
    assert line == f"error: {bad}: channel /emg/raw: chunk at offset {offset} fails its CRC check", line
    assert bad.read_bytes() == flipped(good, tmp_path / "again.mcap", at).read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.mcap", "bad.mcap", "good"]
    # Processed while sound, damaged after: not "fresh", and no view of it.
    from pipeline.cli import main

    assert main(["run", str(good), *run]) == 0
    capsys.readouterr()
    bad = flipped(good, bad, chunk_payload_offset(good, "/emg/raw")[1])
    before = bad.read_bytes()
    offset = chunk_payload_offset(bad, "/emg/raw")[0]
    for command in (("run", str(bad), *run), ("view", str(bad), "--save", str(tmp_path / "v.rrd"), "--no-spawn")):
        line = cli_error(capsys, *command)
        assert line.startswith(f"error: {bad}: channel /emg/raw: chunk at offset {offset} ") and "CRC" in line, line
    assert bad.read_bytes() == before and not (tmp_path / "v.rrd").exists()
    # An existing recording is never reported unchanged by a second ingest when it is damaged.
    flipped(good, good, chunk_payload_offset(good, "/emg/raw")[1])
    with pytest.raises(PipelineError, match=f"^{good}: channel /emg/raw: chunk at offset .* fails its CRC check; "
                                            "pass --overwrite to ingest it again"):
        seth2019.ingest("ABD01", good.parent)


def test_a_cut_live_journal_names_recover(tmp_path):
    from test_recording import _protobuf_journal

    path = tmp_path / "live.mcap"
    _, ends = _protobuf_journal(path)
    path.write_bytes(path.read_bytes()[:ends[1] + 100])
    with pytest.raises(PipelineError, match=f"truncated MCAP file .*`pipeline recover {path}`"):
        Recording.open(path)
    # A damaged chunk inside a journal: recover keeps what came before it.
    good = tmp_path / "good.mcap"
    _protobuf_journal(good)
    raw = bytearray(good.read_bytes())
    raw[ends[1] + 80] ^= 0x20
    path.write_bytes(bytes(raw))
    with pytest.raises(PipelineError, match=f"chunk at offset {ends[1]} .*`pipeline recover {path}`"):
        Recording.open(path)
    assert Recording.open(path, recover=True).info("/robot/joint_position").count == 400


def test_a_fifo_is_refused_before_it_is_opened(tmp_path):
    fifo = tmp_path / "r.mcap"
    os.mkfifo(fifo)
    for command in (("info", str(fifo)), ("ingest", "ros2", str(fifo), "--out", str(tmp_path / "o")),
                    ("live", "--source", f"replay:{fifo}", "--duration", "1")):
        assert_one_line_error(run_cli(*command), str(fifo), "not a regular file")


# --- what a message may hold -------------------------------------------------------------------


def _json_recording(path: Path, messages: list[bytes], schema: str = "pipeline.GeneralizedCoordinates",
                    unit: str = "rad") -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema, "jsonschema", schema_bytes(schema, ("a",), (unit,)))
        cid = w.register_channel("/q", "json", sid, {"names": '["a"]', "units": f'["{unit}"]', "role": "raw"})
        for i, m in enumerate(messages):
            w.add_message(cid, log_time=i, data=m, publish_time=i)
        w.finish()
    return path


@pytest.mark.parametrize("value, why", [("NaN", "NaN is not a JSON number"), ("Infinity", "Infinity is not a JSON"),
                                        ("1e999", "1e999 is not a finite number"), ("-1e999", "not a finite number"),
                                        ("1" + "0" * 400, "beyond any finite double")])
def test_json_messages_hold_finite_numbers_only(tmp_path, value, why):
    path = _json_recording(tmp_path / "j.mcap", [b'{"a": 1.0}', b'{"a": %s}' % value.encode()])
    with pytest.raises(PipelineError, match=f"j.mcap: channel /q: message 1 violates schema .*{why}"):
        Recording.open(path).read("/q")


def test_nan_is_a_missing_value_only_where_the_schema_says_so(tmp_path):
    # A marker gap is null in JSON (NaN in numpy); a NaN token is not JSON, a coordinate is never missing.
    gap = _json_recording(tmp_path / "m.mcap", [b'{"a": null}', b'{"a": {"x": 1, "y": 2, "z": 3}}'],
                          "pipeline.MarkerPositions", "m")
    assert np.isnan(Recording.open(gap).read("/q").values[0]).all()
    with pytest.raises(PipelineError, match="m2.mcap: channel /q: message 0 violates schema"):
        Recording.open(_json_recording(tmp_path / "m2.mcap", [b'{"a": {"x": 1, "y": NaN, "z": 3}}'],
                                       "pipeline.MarkerPositions", "m")).read("/q")
    with pytest.raises(PipelineError, match="q.mcap: channel /q: message 0 violates schema"):
        Recording.open(_json_recording(tmp_path / "q.mcap", [b'{"a": null}'])).read("/q")


def test_writing_a_value_the_schema_does_not_allow_names_the_recording_and_frame(tmp_path):
    from pipeline.store.channel import Channel

    rec = make_signal_recording(tmp_path / "r.mcap")
    before = (tmp_path / "r.mcap").read_bytes()
    values = np.zeros((4, 1))
    values[2, 0] = np.inf
    ch = Channel("/d/x", "pipeline.GeneralizedCoordinates", ("a",), "rad", np.arange(4), values)
    with pytest.raises(PipelineError, match=r"r.mcap: channel /d/x: frame 2: value 'a' is infinite"):
        append(rec, [ch], Provenance("test", "1", {}, "0" * 16, {}, {}))
    values = np.zeros((4, 1))
    values[2, 0] = np.nan
    ch = Channel("/d/x", "pipeline.GeneralizedCoordinates", ("a",), "rad", np.arange(4), values)
    with pytest.raises(PipelineError, match=r"r.mcap: channel /d/x: frame 2: value 'a' is NaN"):
        append(rec, [ch], Provenance("test", "1", {}, "0" * 16, {}, {}))
    assert (tmp_path / "r.mcap").read_bytes() == before


# --- metadata read from a file -------------------------------------------------------------------


@pytest.mark.parametrize("edit, why", [
    (lambda m: m["channel_digests"].update(digests="{bad"), "channel_digests.digests is not valid JSON"),
    (lambda m: m["provenance/ingest.test"].update(outputs="[1, 2]"), "provenance/ingest.test: outputs is not a JSON object"),
    (lambda m: m["provenance/ingest.test"].update(inputs='{"a": 1}'), "inputs is not an object of name -> digest"),
    (lambda m: m["recording"].update(model_file="/etc/passwd"), "recording.model_file '/etc/passwd' is not a path inside"),
    (lambda m: m["recording"].update(model_file="model/../../x.osim"), "recording.model_file"),
    (lambda m: m["recording"].update(model_sha256="../../x"), "recording.model_sha256 '../../x' is not a SHA-256"),
])
def test_metadata_that_later_reads_trust_is_checked_when_the_recording_opens(tmp_path, edit, why):
    make_signal_recording(tmp_path / "r.mcap")
    bad = rewrite(tmp_path / "r.mcap", tmp_path / "bad.mcap", metadata=edit)
    with pytest.raises(PipelineError, match=f"bad.mcap: metadata .*{why}"):
        Recording.open(bad)


def test_a_channel_with_damaged_names_or_rate_is_refused_on_opening(tmp_path):
    make_signal_recording(tmp_path / "r.mcap")
    with open(tmp_path / "r.mcap", "rb") as f:
        r = FileReader(f)
        out = io.BytesIO()
        w = FileWriter(out, layout.PROFILE)
        for s in r.schemas.values():
            w.add_schema(s.id, s.name, s.encoding, s.data)
        for c in r.channels.values():
            w.add_channel(c.id, c.topic, c.message_encoding, c.schema_id, {**c.metadata, "sample_rate_hz": "inf"})
        w.finish()
    (tmp_path / "bad.mcap").write_bytes(out.getvalue())
    with pytest.raises(PipelineError, match="bad.mcap: channel /signal: metadata sample_rate_hz 'inf'"):
        Recording.open(tmp_path / "bad.mcap")


def test_dataset_paths_from_files_stay_inside_their_folder():
    assert data.inside("model/TSM_subject_noWeight.osim") and data.inside("./model/x.osim")
    for bad in ("../x", "model/../../x", "/etc/passwd", "", "a\0b"):
        assert not data.inside(bad)
    with pytest.raises(PipelineError, match="not a path inside the dataset folder"):
        data.path("../../etc/passwd")
    with pytest.raises(PipelineError, match="is not a SHA-256"):
        model_input.path_of({"model_file": model_input.ATTACHED, "model_sha256": "../../../etc/passwd"})
    assert model_input.ATTACHED.startswith(layout.ATTACHED_PREFIX)


def test_provenance_from_a_damaged_record_is_one_line():
    good = Provenance("s", "1", {"k": 1}, "d" * 16, {"/a": "x"}, {"/b": "y"}).to_record()
    assert Provenance.from_record(good).params == {"k": 1}
    for key, value, why in (("params", "{bad", "params is not valid JSON"), ("outputs", "[1]", "outputs is not a JSON object"),
                            ("inputs", '{"a": null}', "inputs is not an object of name -> digest")):
        with pytest.raises(PipelineError, match=f"^here: {why}"):
            Provenance.from_record({**good, key: value}, "here")
    with pytest.raises(PipelineError, match="no 'outputs'"):
        Provenance.from_record({k: v for k, v in good.items() if k != "outputs"}, "here")


# --- the reader of damaged files ------------------------------------------------------------------


def test_find_damage_names_the_chunk_and_its_topics(tmp_path):
    make_signal_recording(tmp_path / "r.mcap", n=3000)
    offset, at = chunk_payload_offset(tmp_path / "r.mcap")
    bad = flipped(tmp_path / "r.mcap", tmp_path / "bad.mcap", at)
    with open(bad, "rb") as f:
        assert mcap_scan.find_damage(f) == f"chunk at offset {offset} fails its CRC check (messages of /signal)"
    with open(tmp_path / "r.mcap", "rb") as f:
        assert mcap_scan.find_damage(f) is None
    # A flipped summary fails the footer's CRC; the data section still reads, front to back.
    bad = flipped(tmp_path / "r.mcap", tmp_path / "sum.mcap", summary_start(tmp_path / "r.mcap") + 30)
    with open(bad, "rb") as f, pytest.raises(mcap_scan.McapError, match="summary section .* fails its CRC check"):
        mcap_scan.check_summary_crc(f)
    rec = Recording.open(bad)
    assert rec.source.layout == "stream" and len(rec.read("/signal")) == 3000


# --- ROS 2 bags ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("damaged-bag")
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--out", str(folder / "abd.mcap"))
    assert result.returncode == 0, result.stderr
    return folder / "abd.mcap"


def rebag(src: Path, dst: Path, edit) -> Path:
    """The bag written again by the mcap library, ``edit(topic, index, data) -> data`` on each message."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        summary = r.get_summary()
        w = Writer(out)
        w.start("ros2", "test")
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
                for cid, c in summary.channels.items()}
        seen: dict[str, int] = {}
        for _, channel, m in r.iter_messages(log_time_order=True):
            i = seen[channel.topic] = seen.get(channel.topic, -1) + 1
            w.add_message(cids[channel.id], m.log_time, edit(channel.topic, i, m.data), m.publish_time, m.sequence)
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()
    return dst


def _wrench(edit):
    dec, enc = Ros2Decoder(), Ros2Encoder()

    def on(topic, i, payload):
        if topic != WRENCH:
            return payload
        stamp, values = dec.decode("wrench", payload)
        return enc.wrench(*edit(i, stamp, values))
    return on


def test_a_damaged_chunk_of_a_bag_names_its_offset_for_every_command(bag, tmp_path):
    offset, at = chunk_payload_offset(bag)
    bad = flipped(bag, tmp_path / "bad.mcap", at)
    before = bad.read_bytes()
    assert_one_line_error(run_cli("info", str(bad)), str(bad), f"chunk at offset {offset}", "does not decompress")
    for command in (("ingest", "ros2", str(bad), "--out", str(tmp_path / "out")),
                    ("live", "--source", f"replay:{bad}", "--duration", "1", "--viewer", "none")):
        assert_one_line_error(run_cli(*command), str(bad), f"chunk at offset {offset}", WRENCH)
    assert bad.read_bytes() == before and not (tmp_path / "out").exists()


def test_a_damaged_chunk_in_a_rosbag2_folder_names_the_file(bag, tmp_path):
    folder = tmp_path / "split"
    folder.mkdir()
    offset, at = chunk_payload_offset(bag)
    flipped(bag, folder / "split_0.mcap", at)
    with pytest.raises(PipelineError, match=f"split_0.mcap: cannot read the bag \\(chunk at offset {offset}"):
        ros2.read_session(folder)


def test_a_bag_folder_lists_only_files_inside_it(bag, tmp_path):
    folder = tmp_path / "b"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
                                          f"  relative_file_paths:\n  - ../{bag.name}\n")
    (tmp_path / bag.name).write_bytes(bag.read_bytes())
    with pytest.raises(PipelineError, match=f"metadata.yaml: relative_file_paths lists '../{bag.name}', which is not a "
                                            "path inside the bag folder"):
        ros2.read_session(folder)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_bag_message_that_is_not_finite_names_the_topic_and_message(bag, tmp_path, value):
    def edit(i, stamp, values):
        if i == 10:
            values = values.copy()
            values[1] = value
        return stamp, values
    bad = rebag(bag, tmp_path / "bad.mcap", _wrench(edit))
    for command in (("ingest", "ros2", str(bad), "--out", str(tmp_path / "out")),
                    ("live", "--source", f"replay:{bad}", "--duration", "1", "--viewer", "none")):
        assert_one_line_error(run_cli(*command), str(bad), f"topic {WRENCH}: message 10: wrench.force.y is {value}")
    assert not (tmp_path / "out").exists()
    # Live from a robot: such a payload is counted as a decode error of its topic.
    with pytest.raises(DecodeError, match="value force.y is"):
        Ros2Decoder().decode("wrench", Ros2Encoder().wrench(0, [0.0, value, 0.0, 0.0, 0.0, 0.0]))


def test_a_topic_stamped_by_another_clock_is_refused_not_waited_for(bag, tmp_path):
    bad = rebag(bag, tmp_path / "bad.mcap", _wrench(lambda i, stamp, values: (i * 10_000_000, values)))
    result = run_cli("live", "--source", f"replay:{bad}", "--duration", "1", "--viewer", "none")
    assert_one_line_error(result, str(bad), f"topic {WRENCH} is stamped 0.000 .. 3.000 s", "do not overlap")


def test_a_cut_cdr_message_is_counted_with_its_index(bag, tmp_path):
    bad = rebag(bag, tmp_path / "bad.mcap", lambda topic, i, d: d[:len(d) // 2] if topic == WRENCH and i == 7 else d)
    _, meta, _ = ros2.read_session(bad)
    [warning] = json.loads(meta["recording"]["warnings"])
    assert f"topic {WRENCH}: 1 of 301" in warning and "bad.mcap message 7" in warning


def test_a_channel_id_given_a_second_meaning_is_refused(tmp_path):
    # A reader takes the last definition: one topic's messages would be read as another's.
    src = tmp_path / "r.mcap"
    make_signal_recording(src)
    with open(src, "rb") as f:
        r = FileReader(f)
        out = io.BytesIO()
        w = FileWriter(out, layout.PROFILE)
        for s in r.schemas.values():
            w.add_schema(s.id, s.name, s.encoding, s.data)
        for c in r.channels.values():
            w.add_channel(c.id, c.topic, c.message_encoding, c.schema_id, c.metadata)
            w.add_channel(c.id, "/elsewhere", c.message_encoding, c.schema_id, c.metadata)
        for ref in r.chunks:
            w.copy_chunk(r.raw_chunk(ref), ref)
        for kind, records in r.metadata.items():
            w.add_metadata(kind, records)
        w.finish()
    bad = tmp_path / "twice.mcap"
    bad.write_bytes(out.getvalue())
    with pytest.raises(mcap_scan.McapError, match=r"the record at offset \d+ gives channel id \d+ a second, different"):
        list(mcap_scan.walk(bad.read_bytes()))
    # (An indexed file is read by its summary, which defines each id once: the data section's
    # records are read, and so checked, when a file is read front to back.)
    # The same record twice, as writers repeat them, is one definition.
    assert list(mcap_scan.walk(src.read_bytes()))
