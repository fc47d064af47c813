"""``pipeline info``: a recording's channels, schemas, counts, time spans and provenance, and
``pipeline export``: one channel as a table (time in s, one column per value).

:func:`info_dict` (what ``info --json`` prints) and :func:`export_channel` (the atomic table
write) are the commands' work; the rest is rendering.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.table import Table

from pipeline.store.atomic import replacing
from pipeline.errors import OptionError, PipelineError
from pipeline.recording import Recording
from pipeline.cli.common import Subparsers, err, out, print_json
from pipeline.cli.outputs import file_target, not_an_input


def info_dict(rec: Recording) -> dict[str, Any]:
    """When the session began (``start``: UTC, Unix ns and the clock, or None), every channel of
    ``rec`` (topic, schema, count, span in s of session time, stage, parameter digest, role,
    names, units, rate, digest), its metadata and every provenance record."""
    from pipeline.reports.validate import session_start

    channels = []
    for c in rec.channels():
        prov = rec.provenance(c.stage) if c.stage else None
        channels.append({
            "topic": c.topic,
            "schema": c.schema,
            "count": c.count,
            "start": None if c.start_ns is None else c.start_ns / 1e9,
            "end": None if c.end_ns is None else c.end_ns / 1e9,
            "stage": c.stage,
            "params_digest": prov.params_digest if prov else None,
            "role": c.metadata.get("role", "raw"),
            "names": c.names,
            "units": json.loads(c.metadata.get("units", "[]")),
            "sample_rate_hz": float(c.metadata["sample_rate_hz"]) if "sample_rate_hz" in c.metadata else None,
            "digest": c.digest,
        })
    return {
        "path": str(rec.path),
        "start": session_start(rec),
        "channels": channels,
        "metadata": dict(rec.recording_metadata),
        "provenance": [{"stage": p.stage, "code_version": p.code_version, "params": p.params,
                        "params_digest": p.params_digest, "inputs": dict(p.inputs), "outputs": dict(p.outputs)}
                       for p in rec.provenances()],
    }


def _open(path: str) -> Recording:
    """The recording, or a live recording whose writer was killed, read up to its last complete
    chunk; any other damaged file stays an error."""
    from pipeline.live import journal

    try:
        return Recording.open(path)
    except PipelineError:
        try:
            rec = Recording.open(path, recover=True)
        except PipelineError:
            rec = None
        if rec is None or not journal.is_journal(rec):
            raise
        return rec


def cmd_info(args: argparse.Namespace) -> int:
    from pipeline.live import journal

    rec = _open(args.recording)
    rec.verify()  # every chunk, not only those a channel read would touch
    info = info_dict(rec)
    if journal.is_journal(rec):
        info["live"] = ("interrupted: the writer stopped without closing the file (" + rec.truncated + "); "
                        f"`pipeline recover {rec.path}` finishes it") if rec.truncated else \
            "being written by `pipeline live` (or stopped before finishing it)"
    if args.json:
        print_json(info)
        return 0
    print_info(rec, info)
    return 0


def _what(meta: dict[str, str]) -> str:
    """What the session was: a robot's exercise, stiffness and robot; a trial's movement and load."""
    from pipeline.robot.session import session_labels

    if meta.get("dataset") == "robot":
        s = session_labels(meta)
        k = s["stiffness_N_per_m"]
        return f": {s['exercise'] or '?'}, K = {'?' if k is None else f'{k:g}'} N/m, {s['robot'] or '?'}"
    parts = [meta["movement"]] if meta.get("movement") else []
    parts += [f"{meta['load_kg']} kg"] if meta.get("load_kg") else []
    return f": {', '.join(parts)}" if parts else ""


def _start(info: dict[str, Any]) -> str:
    start = info["start"]
    if start is None:
        return "session start: unknown (the recording kept no clock: written before recordings did)"
    return f"session start: {start['utc']} ({start['clock']})"


def print_info(rec: Recording, info: dict[str, Any]) -> None:
    meta = info["metadata"]
    title = f"{rec.path}"
    if meta:
        title += f"  ({meta.get('dataset', '')} {meta.get('trial', '')}{_what(meta)})"
    out.print(title, highlight=False)
    out.print(_start(info), highlight=False)
    if meta.get("storage"):  # a robot session: how its bag was stored and which stack recorded it
        try:
            stack = json.loads(meta.get("stack_conventions") or "{}").get("stack")
        except (ValueError, AttributeError, RecursionError):  # a hand-edited record: not worth refusing the listing
            stack = None
        out.print(f"bag: {meta.get('source_bag', '')} ({meta['storage']}){f'; stack: {stack}' if stack else ''}",
                  highlight=False)
    table = Table("topic", "schema", "count", "start s", "end s", "rate Hz", "stage", "params", box=None)
    for c in info["channels"]:
        table.add_row(c["topic"], c["schema"], str(c["count"]),
                      "-" if c["start"] is None else f"{c['start']:.3f}",
                      "-" if c["end"] is None else f"{c['end']:.3f}",
                      "-" if c["sample_rate_hz"] is None else f"{c['sample_rate_hz']:g}",
                      c["stage"], (c["params_digest"] or "-")[:12])
    out.print(table)
    if meta.get("notes"):
        out.print(f"notes: {meta['notes']}")
    if info.get("live"):
        out.print(f"live recording: {info['live']}")


def table_format(target: Path) -> str:
    """The table format ``target``'s suffix names (``.parquet`` or ``.csv``)."""
    suffix = target.suffix.lower()
    if suffix not in (".parquet", ".csv"):
        raise OptionError("--out", f"unknown format {suffix or '(none)'}; use .parquet or .csv", target)
    return suffix


def export_channel(rec: Recording, topic: str, target: Path) -> tuple[int, int]:
    """Write channel ``topic`` of ``rec`` to ``target`` (.parquet, with the channel's topic,
    schema, units and recording in its metadata, or .csv at full precision), atomically: a
    failure leaves no file. Returns (rows, columns)."""
    suffix = table_format(target)
    channel = rec.read(topic)
    frame = channel.to_dataframe()
    units = ["s", *channel.flat_units()]  # time first
    with replacing(target) as tmp:
        if suffix == ".parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pandas(frame, preserve_index=False)
            # Each field's unit in its own metadata, as a reader of one column finds it.
            table = table.cast(pa.schema([f.with_metadata({b"unit": u.encode()}) for f, u in zip(table.schema, units)]))
            info = rec.info(topic)
            table = table.replace_schema_metadata({
                b"topic": info.topic.encode(), b"schema": info.schema.encode(),
                b"units": info.metadata.get("units", "[]").encode(), b"recording": str(rec.path).encode()})
            pq.write_table(table, tmp, compression="zstd")
        else:
            # Two header rows, names then units, as motion-capture exports have them
            # (pandas: read_csv(path, header=[0, 1]), or skiprows=[1] for the names alone).
            import pandas as pd

            frame.columns = pd.MultiIndex.from_arrays([frame.columns, units])
            frame.to_csv(tmp, index=False, float_format="%.17g")
    return len(frame), frame.shape[1]


def cmd_export(args: argparse.Namespace) -> int:
    target = file_target("--out", args.out, "a .parquet or .csv file")
    table_format(target)  # a bad --out is its error, before the recording is opened
    not_an_input("--out", target, [Path(args.recording)])
    rec = Recording.open(args.recording)
    rec.verify()  # a table from a damaged file is not written, whichever chunk the damage is in
    rows, columns = export_channel(rec, args.channel, target)
    err.print(f"wrote {rows} rows x {columns} columns of {args.channel} to {target}")
    return 0


def register(sub: Subparsers) -> None:
    i = sub.add_parser("info", help="channels, schemas, counts, time spans and provenance of a recording")
    i.add_argument("recording", metavar="RECORDING")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=cmd_info)

    e = sub.add_parser("export", help="write one channel as a table (time in s, one column per value)")
    e.add_argument("recording", metavar="RECORDING")
    e.add_argument("--channel", required=True, metavar="TOPIC")
    e.add_argument("--out", required=True, metavar="FILE.parquet|FILE.csv")
    e.set_defaults(func=cmd_export)
