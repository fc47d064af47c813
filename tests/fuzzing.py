"""Hostile input from a seed: damaged dataset files, recordings (broken, or valid MCAP with crafted
metadata), ROS 2 bags and bag folders, session files and options, each run through a command that
reads it.

Every case is input that is wrong beyond doubt (a cut row, ``inf`` as a time, a flipped byte in
a compressed chunk, a string where a number belongs, ``1_0`` or full-width digits where a number
belongs, a rate of 1e-300 Hz, JSON nested 100000 deep, an output under a file), so the one
acceptable outcome is the
project's promise: exit code 2, one line on stderr that starts ``error:`` and names the input
(the file, the option or the setting), no traceback, nothing on stdout, and the case's folder
exactly as it was (no output left, no input changed). Anything else is counted by kind:
``internal error``, ``hang``, ``accepted`` (exit 0), ``noise`` (more than the one line),
``unnamed``, ``touched``, ``exit N``.

Commands run in-process (``pipeline.cli.main``) in a few long-lived worker processes, so each
case costs its command's work, not an interpreter's start; a worker that overruns a case's
time limit is killed (the case is a hang) and replaced. Standard output and error are captured
at the file-descriptor level, so OpenSim's and numpy's own prints count too.

    python -m tests.fuzzing --cases 300 --seed 0      # the counts, and each failure
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import random
import shutil
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence
from pipeline import catalogue

CLEAN = "clean"
TIMEOUT_S = 60.0
TRIAL = "ABD01"
# The kinematics on the published IK (no solve, about a second): the `processed` base is fresh for it.
FRESH_KINEMATICS = ("--stage", "kinematics", "--kinematics", "reference", "--no-view")
SHORT_S = 1.0  # the fuzz dataset's trial: the first second of ABD01, its headers made to agree


@dataclass(frozen=True)
class Case:
    kind: str  # family/damage, e.g. "trc/time-inf"
    argv: tuple[str, ...]
    names: tuple[str, ...]  # the error line must name one of these
    cwd: str  # the case's folder, which must be left as it was
    env: tuple[tuple[str, str], ...] = ()


@dataclass
class Outcome:
    case: Case
    verdict: str
    code: int | None
    err: str
    seconds: float


# --- running a command in-process, captured ------------------------------------------------


def _snapshot(folder: Path) -> dict[str, str]:
    """Every entry under ``folder``: a file by its bytes' digest, a link by its target, a folder,
    a FIFO by its kind (never opened)."""
    seen = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root, name)
            rel = str(p.relative_to(folder))
            if p.is_symlink():
                seen[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                seen[rel] = "dir"
            elif p.is_file():
                seen[rel] = hashlib.sha1(p.read_bytes()).hexdigest()
            else:
                seen[rel] = "special"
    return seen


@contextlib.contextmanager
def _captured() -> Iterator[list[str]]:
    """fds 1 and 2 into files for the block; yields [stdout, stderr] filled in at its end."""
    got = ["", ""]
    sys.stdout.flush(), sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    os.dup2(files[0].fileno(), 1), os.dup2(files[1].fileno(), 2)
    try:
        yield got
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        os.dup2(saved[0], 1), os.dup2(saved[1], 2)
        for i, f in enumerate(files):
            f.seek(0)
            got[i] = f.read().decode("utf-8", "replace")
            f.close()
        os.close(saved[0])
        os.close(saved[1])


def run_case(case: Case) -> tuple[int | None, str, str]:
    """The command of ``case`` in this process: exit code, stdout, stderr."""
    from pipeline.cli import main

    old_env = {k: os.environ.get(k) for k, _ in case.env}
    old_cwd = os.getcwd()
    os.environ.update(dict(case.env))
    os.chdir(case.cwd)
    code: int | None
    try:
        with _captured() as got:
            try:
                code = main(list(case.argv))
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # escaped the CLI's handler: shown as it would be
                import traceback

                traceback.print_exc()
                code = 1
    finally:
        os.chdir(old_cwd)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return code, got[0], got[1]


def verdict(case: Case, code: int | None, out: str, err: str, before: dict, after: dict) -> str:
    text = out + err
    lines = [line for line in err.splitlines() if line.strip()]
    if code is None:
        return "hang"
    if "Traceback (most recent call last)" in text:
        return "traceback"
    if "internal error" in text:
        return "internal error"
    if code == 0:
        return "accepted"
    if code != 2:
        return f"exit {code}"
    if len(lines) != 1 or out.strip():
        return "noise"
    if not lines[0].startswith("error: ") or not any(n in lines[0] for n in case.names):
        return "unnamed"
    if before != after:
        return "touched"
    return CLEAN


def _worker(conn) -> None:
    os.environ.setdefault("PIPELINE_PROGRESS", "")
    while True:
        case = conn.recv()
        if case is None:
            return
        before = _snapshot(Path(case.cwd))
        t0 = time.perf_counter()
        code, out, err = run_case(case)
        seconds = time.perf_counter() - t0
        after = _snapshot(Path(case.cwd))
        conn.send(Outcome(case, verdict(case, code, out, err, before, after), code, (err + out).strip(), seconds))


class Pool:
    """Worker processes, each running cases one at a time; one that overruns is replaced."""

    def __init__(self, workers: int, timeout_s: float = TIMEOUT_S):
        self.ctx = mp.get_context("spawn")
        self.timeout_s = timeout_s
        self.slots = [self._start() for _ in range(workers)]

    def _start(self):
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker, args=(child,))  # not daemonic: live mode starts processes
        proc.start()
        return [proc, parent, None, 0.0]  # process, pipe, case in hand, when it was sent

    def run(self, cases: Sequence[Case], on_outcome: Callable[[Outcome], None] | None = None) -> list[Outcome]:
        todo, outcomes = list(cases), []
        while todo or any(s[2] for s in self.slots):
            for s in self.slots:
                if s[2] is None and todo:
                    s[2], s[3] = todo.pop(0), time.monotonic()
                    s[1].send(s[2])
            for i, s in enumerate(self.slots):
                if s[2] is None:
                    continue
                if s[1].poll(0.02):
                    try:
                        o = s[1].recv()
                    except (EOFError, OSError):  # the worker died (a crash in an engine)
                        o = Outcome(s[2], "crash", None, "worker process died", time.monotonic() - s[3])
                        self.slots[i] = self._start()
                    else:
                        s[2] = None
                    outcomes.append(o)
                    if on_outcome:
                        on_outcome(o)
                elif time.monotonic() - s[3] > self.timeout_s:
                    o = Outcome(s[2], "hang", None, f"no end after {self.timeout_s:.0f} s", self.timeout_s)
                    s[0].kill()
                    s[0].join()
                    self.slots[i] = self._start()
                    outcomes.append(o)
                    if on_outcome:
                        on_outcome(o)
        return outcomes

    def close(self) -> None:
        for proc, pipe, _, _ in self.slots:
            with contextlib.suppress(OSError):
                pipe.send(None)
            proc.join(5)
            if proc.is_alive():
                proc.kill()


# --- the bases: a short dataset, recordings, a bag, a session file --------------------------


@dataclass
class Bases:
    root: Path
    dataset: Path  # the short dataset (symlinks but for the trial's own three files)
    files: dict[str, str]  # the trial's files relative to the dataset: markers, emg, ik
    recordings: list[Path]
    bag: Path
    session: dict  # a session file's settings, all given
    cache: Path
    bag_folder: Path  # a rosbag2 folder: metadata.yaml and its split .mcap files
    calibration: Path  # a shoulder calibration bag
    processed: Path  # the trial's recording with the kinematics run (on the reference IK): fresh
    few: Path  # the trial ingested from a marker file with two markers in each frame
    sqlite_bag: Path  # a rosbag2 folder in sqlite3 storage (as Humble records)
    zstd_bag: Path  # a rosbag2 folder of zstd file-compressed MCAP


def _short_trial(src: Path, dst: Path, files: dict[str, str]) -> None:
    """``dst`` laid out like the dataset in ``src``: symlinks, but the trial's markers, EMG and
    reference IK cut to their first :data:`SHORT_S` s with their headers made to agree."""
    for p in src.rglob("*"):
        if p.is_file():
            (dst / p.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (dst / p.relative_to(src)).symlink_to(p)
    for key in ("markers", "emg", "ik"):
        (dst / files[key]).unlink()
    trc = (src / files["markers"]).read_text().splitlines()
    rate = float(trc[2].split("\t")[0])
    n = int(SHORT_S * rate)
    head = trc[2].split("\t")
    head[2] = head[7] = str(n)
    (dst / files["markers"]).write_text("\n".join(trc[:2] + ["\t".join(head)] + trc[3:5 + n]) + "\n")
    exp = (src / files["emg"]).read_text().splitlines()
    at = next(i for i, line in enumerate(exp) if line.startswith("Frame #"))
    emg_rate = float(next(line for line in exp if "Measurement rate" in line).split("\t")[0])
    exp = [f"{SHORT_S:.3f}\t// Data capture period" if "Data capture period" in line else line for line in exp]
    (dst / files["emg"]).write_text("\n".join(exp[:at + 1 + int(SHORT_S * emg_rate)]) + "\n")
    # The trial's movement phases inside its first second, so that they agree with the markers.
    from scipy.io import loadmat, savemat

    from pipeline.sources import seth2019

    timings_file = dst / "reference/timings_matrix_experiments.mat"
    timings = loadmat(src / "reference/timings_matrix_experiments.mat")["timings_matrix"].astype(float)
    timings[seth2019.TRIALS.index(TRIAL)] = (0.1 * SHORT_S, 0.9 * SHORT_S, 0.5 * SHORT_S)  # start, end, peak
    timings_file.unlink()
    savemat(timings_file, {"timings_matrix": timings})
    mot = (src / files["ik"]).read_text().splitlines()
    end = next(i for i, line in enumerate(mot) if line.strip().lower() == "endheader")
    mot = [f"nRows={n}" if line.startswith("nRows=") else line for line in mot]
    (dst / files["ik"]).write_text("\n".join(mot[:end + 2 + n]) + "\n")


FEW_MARKERS = 2  # in each frame of the `few` base: fewer than the kinematics' min_markers (6)


def _few_markers(src: Path, dst: Path, markers: str) -> None:
    """``dst``: the dataset in ``src`` (links), but its marker file with the first
    :data:`FEW_MARKERS` markers of each row kept and the others blank (gaps)."""
    for p in src.rglob("*"):
        if p.is_file() or p.is_symlink():
            (dst / p.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (dst / p.relative_to(src)).symlink_to(p.resolve())
    lines = (src / markers).read_text().splitlines()
    keep = 2 + 3 * FEW_MARKERS
    rows = ["\t".join(f[:keep] + [""] * (len(f) - keep)) for f in (line.split("\t") for line in lines[5:])]
    (dst / markers).unlink()
    (dst / markers).write_text("\n".join(lines[:5] + rows) + "\n")


def build_bases(root: Path) -> Bases:
    """The inputs every case damages a copy of, made once (about 10 s)."""
    from pipeline.models import data
    from pipeline.robot.session import Session
    from pipeline.sources import seth2019

    root.mkdir(parents=True, exist_ok=True)
    cache = Path(os.environ.get("PIPELINE_CACHE") or root / "cache")
    os.environ["PIPELINE_CACHE"] = str(cache)
    t = seth2019.trial(TRIAL)
    files = {k: t.files()[k] for k in ("markers", "emg", "ik")}
    dataset = root / "dataset"
    if not dataset.exists():
        _short_trial(data.root(), dataset, files)
    base = root / "base"
    base.mkdir(exist_ok=True)
    rec = base / f"{TRIAL}.mcap"
    bag = base / "session.mcap"
    robot = base / "robot"
    bag_folder = base / "bagdir"
    calibration = base / "cal.mcap"
    processed = base / "processed" / f"{TRIAL}.mcap"
    few = base / "few" / f"{TRIAL}.mcap"
    sqlite_bag, zstd_bag = base / "sqlite", base / "zstd"
    old = os.environ.get("PIPELINE_DATA")
    os.environ["PIPELINE_DATA"] = str(dataset)
    try:
        if not rec.exists():
            _cli(["ingest", "seth2019", "--trial", TRIAL, "--out", str(base)])
        if not bag.exists():
            _cli(["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--out", str(bag)])
        if not (robot / "session.mcap").exists():
            _cli(["ingest", "ros2", str(bag), "--out", str(robot)])
        if not bag_folder.exists():
            _cli(["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--split-s",
                  "1.5", "--out", str(bag_folder)])
        for folder, form in ((sqlite_bag, ("--storage", "sqlite3")), (zstd_bag, ("--compression", "file"))):
            if not folder.exists():
                _cli(["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                      "--stack", "humble-v2.1.2", *form, "--out", str(folder)])
        if not calibration.exists():
            _cli(["simulate", "calibration", "--center=-0.8,0,0.55", "--duration", "5", "--out", str(calibration)])
        if not processed.exists():
            processed.parent.mkdir(exist_ok=True)
            shutil.copyfile(rec, processed)
            _cli(["run", str(processed), *FRESH_KINEMATICS])
        if not few.exists():
            few_dataset = root / "dataset-few"
            if not few_dataset.exists():
                _few_markers(dataset, few_dataset, files["markers"])
            os.environ["PIPELINE_DATA"] = str(few_dataset)
            _cli(["ingest", "seth2019", "--trial", TRIAL, "--out", str(few.parent)])
            os.environ["PIPELINE_DATA"] = str(dataset)
        _cli(["maps", "build"])  # the strain tables, built once (cached), so a case never waits for them
    finally:
        if old is None:
            os.environ.pop("PIPELINE_DATA")
        else:
            os.environ["PIPELINE_DATA"] = old
    defaults = dataclasses.asdict(Session())
    session = {k: list(map(list, v)) if k == "humerus_in_flange" else (list(v) if isinstance(v, tuple) else v)
               for k, v in defaults.items()}
    session["safety"] = Session().safety.as_table()  # a [safety] table as a session file writes it
    return Bases(root, dataset, files, [rec, robot / "session.mcap"], bag, session, cache, bag_folder, calibration,
                 processed, few, sqlite_bag, zstd_bag)


def _cli(argv: list[str]) -> None:
    from pipeline.cli import main

    code = main(argv)
    if code:
        raise RuntimeError(f"making a fuzz base failed: pipeline {' '.join(argv)} exited {code}")


# --- damage ---------------------------------------------------------------------------------


def _toml(settings: dict) -> str:
    def value(v) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(v), repr(v))
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return str(v)

    return "".join(f"{k} = {value(v)}\n" for k, v in settings.items())


def _field_lines(lines: list[str], first: int, sep: str | None) -> list[tuple[int, list[str]]]:
    return [(i, lines[i].split(sep)) for i in range(first, len(lines)) if lines[i].strip()]


def _replace_field(lines: list[str], i: int, j: int, text: str, sep: str | None) -> list[str]:
    parts = lines[i].split(sep)
    parts[j] = text
    return lines[:i] + [(sep or "\t").join(parts)] + lines[i + 1:]


class TextDamage:
    """Damage to one tab- or space-separated text file of the dataset, each sure to be wrong."""

    def __init__(self, fmt: str, lines: list[str]):
        self.fmt, self.lines = fmt, lines
        self.sep = None if fmt == "mot" else "\t"
        if fmt == "trc":
            self.first = 5
        elif fmt == "exp":
            self.first = next(i for i, line in enumerate(lines) if line.startswith("Frame #")) + 1
        else:
            self.first = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader") + 2
        self.rows = _field_lines(lines, self.first, self.sep)
        self.width = len(self.rows[0][1])
        # Columns holding values (not the frame number or time), and the time column if any.
        self.time_col = {"trc": 1, "exp": None, "mot": 0}[fmt]
        self.value_cols = list(range({"trc": 2, "exp": 1, "mot": 1}[fmt], self.width))
        if fmt == "exp":  # a trailing tab leaves an empty last field
            self.value_cols = [j for j in self.value_cols if self.rows[0][1][j].strip()]

    def kinds(self) -> list[str]:
        common = ["cut-mid-row", "not-a-number", "value-non-finite", "empty", "binary", "utf-16", "folder", "fifo",
                  "row-too-long", "value-python-number", "header-python-number", "header-key-twice"]
        return common + {"trc": ["time-non-finite", "time-backwards", "rate", "num-markers", "units", "no-magic",
                                 "value-huge", "time-negative", "values-blank"],
                         "exp": ["rate", "capture-period", "value-huge", "rows-missing", "channel-twice"],
                         "mot": ["time-non-finite", "time-backwards", "n-columns", "n-rows", "no-endheader",
                                 "value-huge"]}[self.fmt]

    def _header_python_number(self, rng: random.Random) -> bytes:
        """A numeric header value written in a form only Python's float()/int() take, the number unchanged."""
        lines = list(self.lines)
        if self.fmt == "trc":
            head = lines[2].split("\t")
            j = rng.choice([0, 2, 3])  # DataRate, NumFrames, NumMarkers: the ones a reader reads
            head[j] = python_number(head[j], rng)
            lines[2] = "\t".join(head)
        elif self.fmt == "exp":
            key = rng.choice(["Measurement rate", "Data capture period"])
            i = next(i for i, line in enumerate(lines) if key in line)
            value, rest = lines[i].split("\t", 1)
            lines[i] = python_number(value, rng) + "\t" + rest
        else:
            key = rng.choice(["nRows=", "nColumns="])
            i = next(i for i, line in enumerate(lines) if line.startswith(key))
            lines[i] = key + python_number(lines[i][len(key):], rng)
        return "\n".join(lines).encode()

    def _header_key_twice(self, rng: random.Random) -> bytes:
        """A header key given twice, with two different values: which one holds is anyone's guess."""
        lines = list(self.lines)
        if self.fmt == "trc":
            keys, values = lines[1].split("\t"), lines[2].split("\t")
            at = next(j for j in range(len(keys)) if not keys[j].strip())  # the first free slot after the keys
            key, value = rng.choice([("DataRate", "50"), ("NumFrames", str(int(values[2]) + 7)), ("NumMarkers", "8"),
                                     ("Units", "m")])
            if at >= len(values):
                values += [""] * (at + 1 - len(values))
            keys[at], values[at] = key, value
            lines[1], lines[2] = "\t".join(keys), "\t".join(values)
        elif self.fmt == "exp":
            key, value = rng.choice([("Measurement rate", "500.000"), ("Data capture period", "2.000")])
            i = next(i for i, line in enumerate(lines) if key in line)
            lines.insert(i + rng.choice([0, 1]), f"{value}\t// {key}")
        else:
            i = next(i for i, line in enumerate(lines) if line.startswith("nRows="))
            key, value = rng.choice([("nRows=", str(len(self.rows) + 3)), ("inDegrees=", "no")])
            lines.insert(i + 1, key + value)
        return "\n".join(lines).encode()

    def make(self, kind: str, rng: random.Random) -> bytes | str:
        """The damaged file's bytes, or "folder" / "fifo" for a file that is neither."""
        lines, sep = self.lines, self.sep
        i, parts = rng.choice(self.rows[1:-1])
        if kind in ("folder", "fifo"):
            return kind
        if kind == "empty":
            return b""
        if kind == "binary":
            return bytes([0x89, 0xff, 0xfe, 0x00]) + rng.randbytes(200)
        if kind == "utf-16":
            return "\n".join(lines).encode("utf-16")
        if kind == "cut-mid-row":
            # Keep the row's first fields and cut after a separator, so the row is short.
            k = rng.randrange(1, len([p for p in parts if p.strip()]) - 1)
            text = (sep or " ").join(parts[:k]) + (sep or " ")
            return ("\n".join(lines[:i] + [text])).encode()
        if kind == "row-too-long":
            return "\n".join(lines[:i] + [lines[i] + (sep or " ") + "1.0" + (sep or " ") + "2.0"] + lines[i + 1:]).encode()
        if kind == "not-a-number":
            j = rng.choice(self.value_cols + ([self.time_col] if self.time_col is not None else []))
            return "\n".join(_replace_field(lines, i, j, rng.choice(["abc", "1,5", "--", "1.2.3", "0x1G", "1e"]), sep)).encode()
        if kind == "value-non-finite":
            bad = ["inf", "-inf", "1e999", "Infinity"] + (["nan", "NaN"] if self.fmt != "trc" else [])
            return "\n".join(_replace_field(lines, i, rng.choice(self.value_cols), rng.choice(bad), sep)).encode()
        if kind == "value-huge":
            huge = ["1e308", "-1e308", "1e300"] + (["99999999999999999999"] if self.fmt == "mot" else [])
            return "\n".join(_replace_field(lines, i, rng.choice(self.value_cols), rng.choice(huge), sep)).encode()
        if kind == "value-python-number":  # the same number, in a form only Python's float() takes
            cols = [j for j in self.value_cols + ([self.time_col] if self.time_col is not None else [])
                    if j < len(parts) and any(c.isdigit() for c in parts[j])]
            j = rng.choice(cols)
            return "\n".join(_replace_field(lines, i, j, python_number(parts[j].strip(), rng), sep)).encode()
        if kind == "header-python-number":
            return self._header_python_number(rng)
        if kind == "header-key-twice":
            return self._header_key_twice(rng)
        if kind == "time-negative":  # the first frame before the capture started
            assert self.time_col is not None
            j, _ = self.rows[0]
            return "\n".join(_replace_field(lines, j, self.time_col, rng.choice(["-5", "-0.01", "-1e-3"]), sep)).encode()
        if kind == "channel-twice":  # one EMG channel's name given to another: two columns, one name
            at = self.first - 1
            names = lines[at].split("\t")
            named = [j for j in range(1, len(names)) if names[j].strip()]
            renamed, kept = rng.sample(named, 2)
            names[renamed] = names[kept]
            return "\n".join(lines[:at] + ["\t".join(names)] + lines[at + 1:]).encode()
        if kind == "time-non-finite":
            assert self.time_col is not None
            return "\n".join(_replace_field(lines, i, self.time_col, rng.choice(["inf", "-inf", "nan", "1e300"]), sep)).encode()
        if kind == "time-backwards":
            j, _ = rng.choice(self.rows[1:-1])
            k = j + 1 if j + 1 < len(lines) and lines[j + 1].strip() else j - 1
            swapped = list(lines)
            swapped[j], swapped[k] = lines[k], lines[j]  # one pair of rows out of order
            if self.fmt == "trc":  # the frame numbers too, so that only time is wrong
                a, b = swapped[j].split("\t"), swapped[k].split("\t")
                a[0], b[0] = b[0], a[0]
                swapped[j], swapped[k] = "\t".join(a), "\t".join(b)
            return "\n".join(swapped).encode()
        if kind == "values-blank":  # every marker value a gap: no capture left, only its frames and times
            gap = rng.choice(["", "nan", "NaN"])
            blanked = list(lines)
            for j, fields in self.rows:
                blanked[j] = "\t".join(fields[:2] + [gap] * (len(fields) - 2))
            return "\n".join(blanked).encode()
        if kind == "rows-missing":  # fewer samples than the header's capture period
            return "\n".join(lines[:self.first + len(self.rows) // 2]).encode()
        if self.fmt == "trc":
            head = lines[2].split("\t")
            if kind == "rate":
                head[0] = rng.choice(["0", "-100", "nan", "inf", "abc", ""])
            elif kind == "num-markers":
                head[3] = rng.choice([str(int(head[3]) + 1), "x", "-1", "0"])
            elif kind == "units":
                head[4] = rng.choice(["furlongs", "", "MM "])
            elif kind == "no-magic":
                return "\n".join(lines[1:]).encode()
            return "\n".join(lines[:2] + ["\t".join(head)] + lines[3:]).encode()
        if self.fmt == "exp":
            key = {"rate": "Measurement rate", "capture-period": "Data capture period"}[kind]
            bad = ["0", "-5", "nan", "inf", "abc"] if kind == "rate" else ["-1", "nan", "inf", "abc"]
            value = rng.choice(bad)
            return "\n".join(f"{value}\t// {key}" if key in line else line for line in lines).encode()
        if kind == "n-columns":
            value = rng.choice(["abc", str(self.width + 1), "-3"])
            return "\n".join(f"nColumns={value}" if l.startswith("nColumns=") else l for l in lines).encode()
        if kind == "n-rows":
            value = rng.choice(["abc", str(len(self.rows) + 5), "1.5"])
            return "\n".join(f"nRows={value}" if l.startswith("nRows=") else l for l in lines).encode()
        if kind == "no-endheader":
            return "\n".join(l for l in lines if l.strip().lower() != "endheader").encode()
        raise ValueError(kind)


def python_number(text: str, rng: random.Random) -> str:
    """``text`` (a number) with its digits grouped by ``_`` or written in Arabic-Indic or full-width digits: the
    same number to Python's float() and int(), but not a number in a data file or an option."""
    pairs = [k for k in range(1, len(text)) if text[k - 1].isdigit() and text[k].isdigit()]
    form = rng.choice(["underscore", "arabic-indic", "full-width"] if pairs else ["arabic-indic", "full-width"])
    if form == "underscore":
        k = rng.choice(pairs)
        return text[:k] + "_" + text[k:]
    zero = 0x0660 if form == "arabic-indic" else 0xFF10
    return "".join(chr(zero + int(c)) if c.isdigit() else c for c in text)


def _chunks(data: bytes) -> list[tuple[int, int, int]]:
    """(start, length, compressed size) of each chunk, from the file's summary."""
    import io

    from mcap.reader import SeekingReader

    summary = SeekingReader(io.BytesIO(data)).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_length, c.compressed_size) for c in summary.chunk_indexes]


def _summary_start(data: bytes) -> int:
    # The footer: opcode, length, summary start, summary offset start, crc, then the magic.
    return struct.unpack_from("<Q", data, len(data) - 8 - 20 - 9 + 9)[0]


BINARY_KINDS = ["truncated", "chunk-byte", "summary-byte", "no-footer", "no-magic", "zeroed", "empty", "text", "folder",
                "fifo", "header-byte", "chunk-replaced", "appended-to-itself"]
# A recording's summary is passed over (the file is read front to back, its data section checked),
# so damage to it is not wrong beyond doubt there; a bag's is read.
BAG_ONLY_KINDS = {"summary-byte"}
# A recording carries its channels' digests, so a chunk swapped for another or a second copy after
# the end is wrong beyond doubt; a bag is taken as the recorder wrote it (kinds left for recordings).
RECORDING_ONLY_KINDS = {"chunk-replaced", "appended-to-itself"}


def damage_binary(data: bytes, kind: str, rng: random.Random) -> bytes | str:
    if kind in ("folder", "fifo"):
        return kind
    if kind == "truncated":
        return data[:rng.randrange(9, len(data) - 1)]
    if kind == "chunk-byte":
        # A byte of one chunk's compressed payload: the chunk no longer decompresses or fails
        # its CRC, whichever the flip makes it.
        start, length, size = rng.choice([c for c in _chunks(data) if c[2] > 16])
        at = start + length - rng.randrange(1, size)
        return data[:at] + bytes([data[at] ^ (1 << rng.randrange(8))]) + data[at + 1:]
    if kind == "summary-byte":
        lo = _summary_start(data)
        at = rng.randrange(lo, len(data) - 8 - 4)
        return data[:at] + bytes([data[at] ^ (1 << rng.randrange(8))]) + data[at + 1:]
    if kind == "header-byte":
        at = rng.randrange(0, 8)
        return data[:at] + bytes([data[at] ^ 0x40]) + data[at + 1:]
    if kind == "no-footer":
        return data[:-(8 + 29)]
    if kind == "no-magic":
        return data[:-8]
    if kind == "zeroed":
        start, length, _ = rng.choice(_chunks(data))
        at = rng.randrange(start, start + length - 64)
        return data[:at] + bytes(64) + data[at + 64:]
    if kind == "empty":
        return b""
    if kind == "text":
        return b"this is not an MCAP file\n" * 10
    if kind == "chunk-replaced":  # one chunk record in place of another, each valid on its own
        chunks = _chunks(data)
        (a, a_len, _), (b, b_len, _) = rng.sample(chunks, 2)
        return data[:a] + data[b:b + b_len] + data[a + a_len:]
    if kind == "appended-to-itself":
        return data + data
    raise ValueError(kind)


DEEP_JSON = "[" * 100000 + "]" * 100000  # nested beyond any parser's recursion


def rewrite_recording(data: bytes, meta: Callable[[str, dict], None] | None = None,
                      channel: Callable[[str, dict], None] | None = None,
                      extra: Sequence[tuple[str, dict]] = ()) -> bytes:
    """``data`` written again as a valid MCAP file, its records as they were but for what ``meta``
    (a metadata record's name and its map, changed in place), ``channel`` (a topic and its
    channel metadata) and ``extra`` (metadata records added) change: crafted, not broken."""
    import io

    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    reader = make_reader(io.BytesIO(data))
    header = reader.get_header()
    out = io.BytesIO()
    writer = Writer(out, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    writer.start(profile=header.profile, library=header.library)
    summary = reader.get_summary()
    assert summary is not None
    schemas = {sid: writer.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summary.schemas.items()}
    channels = {}
    for cid, ch in summary.channels.items():
        md = dict(ch.metadata)
        if channel:
            channel(ch.topic, md)
        channels[cid] = writer.register_channel(ch.topic, ch.message_encoding, schemas.get(ch.schema_id, 0), md)
    for _, ch, msg in reader.iter_messages(log_time_order=False):
        writer.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
    for record in reader.iter_metadata():
        md = dict(record.metadata)
        if meta:
            meta(record.name, md)
        writer.add_metadata(record.name, md)
    for name, md in extra:
        writer.add_metadata(name, md)
    for a in reader.iter_attachments():
        writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    writer.finish()
    return out.getvalue()


def _set(record: str, key: str, value: str) -> Callable[[str, dict], None]:
    def change(name: str, md: dict) -> None:
        if name == record:
            md[key] = value
    return change


def _metadata_value_byte(data: bytes, key: str, rng: random.Random) -> bytes:
    """One structural character (``{ } [ ] " : ,``) of the JSON text under ``key`` in a metadata
    record, its bit 6 flipped: the text is no longer JSON (MCAP keeps no CRC over metadata, so
    only the reader's parse can tell)."""
    k = struct.pack("<I", len(key)) + key.encode()
    found = data.find(k)
    while True:  # the same bytes as a value (a trial named "session") come first: the key is the one before JSON
        at = found + len(k)
        (n,) = struct.unpack_from("<I", data, at)
        value = data[at + 4:at + 4 + n]
        if value[:1] in (b"{", b"["):
            break
        found = data.index(k, found + 1)
    spots = [at + 4 + j for j, c in enumerate(value) if chr(c) in '{}[]":,']
    hit = rng.choice(spots)
    return data[:hit] + bytes([data[hit] ^ 0x40]) + data[hit + 1:]


CRAFTED_KINDS = ["ik-weights-not-json", "ik-weights-not-object", "ik-weights-bad-weight", "ik-weights-deep",
                 "session-not-json", "session-deep", "live-params-not-object", "names-deep", "names-short",
                 "units-short", "rate-extreme", "marker-rate-not-number", "metadata-byte"]


def craft_recording(b: Bases, kind: str, rng: random.Random) -> tuple[Path, bytes, list[tuple[str, ...]]]:
    """A recording whose metadata (the JSON in its strings, its channels' names, units and rates) is
    crafted wrong: (the recording it came from, its bytes, the commands that read what is wrong)."""
    rec, robot = b.recordings
    name = rec.name
    kinematics: tuple[str, ...] = ("run", name, "--stage", "kinematics", "--frames", "3", "--no-view")
    if kind.startswith("ik-weights"):
        value = {"ik-weights-not-json": rng.choice(["{bad json", '{"ij": 1.0,', "#"]),
                 "ik-weights-not-object": rng.choice(["[1, 2]", '"weights"', "5", "null"]),
                 "ik-weights-deep": DEEP_JSON}.get(kind)
        if value is None:  # one marker's weight not a weight
            weights = json.loads(_metadata(rec, "recording")["ik_marker_weights"])
            weights[rng.choice(list(weights))] = "@"
            value = json.dumps(weights).replace('"@"', rng.choice(['"a"', "NaN", "-1", "Infinity", "null", "1e308"]))
        return rec, rewrite_recording(rec.read_bytes(), _set("recording", "ik_marker_weights", value)), [kinematics]
    if kind.startswith("session"):
        name = robot.name
        value = rng.choice(["{bad", '{"rate_hz": 100,', "[1, 2]"]) if kind == "session-not-json" else DEEP_JSON
        commands: list[tuple[str, ...]] = [("run", name, "--stage", "kinematics", "--frames", "3", "--no-view"),
                                           ("live", "--source", f"replay:{name}", "--duration", "0.3", "--viewer", "none")]
        return robot, rewrite_recording(robot.read_bytes(), _set("recording", "session", value)), commands
    if kind == "live-params-not-object":  # recover must refuse it and leave the file as it was
        params = rng.choice(["{bad", "[1]", "5", '"x"'])
        return rec, rewrite_recording(rec.read_bytes(), extra=[("live", {"params": params, "code_version": "x"})]), \
            [("recover", name)]
    if kind == "marker-rate-not-number":
        value = rng.choice(["abc", "", "1_00", "\u0661\u0660\u0660"])
        return rec, rewrite_recording(rec.read_bytes(), _set("recording", "marker_rate_hz", value)), [kinematics]
    if kind == "metadata-byte":
        src, key = rng.choice([(rec, "ik_marker_weights"), (robot, "session")])
        commands = [("run", src.name, "--stage", "kinematics", "--frames", "3", "--no-view")]
        if src is robot:
            commands.append(("live", "--source", f"replay:{src.name}", "--duration", "0.3", "--viewer", "none"))
        return src, _metadata_value_byte(src.read_bytes(), key, rng), commands
    # A channel's own metadata: every command that opens the channel reads it.
    topic = rng.choice([catalogue.MARKERS.topic, catalogue.EMG_RAW.topic, catalogue.REFERENCE_IK.topic])

    def change(t: str, md: dict) -> None:
        if t != topic:
            return
        if kind == "names-deep":
            md["names"] = DEEP_JSON
        elif kind == "names-short":
            md["names"] = json.dumps(json.loads(md["names"])[:rng.randrange(0, 3)])
        elif kind == "units-short":
            md["units"] = json.dumps(json.loads(md["units"])[:1])
        else:
            md["sample_rate_hz"] = rng.choice(["1e-300", "1e308"])

    commands = [("info", name), ("info", "--json", name), ("export", name, "--channel", topic, "--out", "t.csv")]
    return rec, rewrite_recording(rec.read_bytes(), channel=change), commands


def _metadata(path: Path, record: str) -> dict:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return next(dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == record)


def _place(target: Path, content: bytes | str) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    if content == "folder":
        target.mkdir()
    elif content == "fifo":
        os.mkfifo(target)
    else:
        assert isinstance(content, bytes)
        target.write_bytes(content)


# --- the cases ------------------------------------------------------------------------------


def _dataset_case(b: Bases, folder: Path, key: str, content: bytes | str) -> tuple[Path, dict[str, str]]:
    """A dataset folder of symlinks to the short dataset, with the trial's ``key`` file replaced."""
    ds = folder / "dataset"
    for rel in ("model", "reference", "markers", "emg"):
        src = b.dataset / rel
        for p in src.rglob("*"):
            if p.is_file() or p.is_symlink():
                q = ds / p.relative_to(b.dataset)
                q.parent.mkdir(parents=True, exist_ok=True)
                q.symlink_to(p.resolve() if p.is_symlink() else p)
    target = ds / b.files.get(key, key)  # a trial's file by its key, or any dataset file by its path
    target.unlink()
    _place(target, content)
    return target, {"PIPELINE_DATA": str(ds)}


def _recording_commands(path: str, folder: Path) -> list[tuple[str, ...]]:
    channel = catalogue.MARKERS.topic if path == f"{TRIAL}.mcap" else catalogue.JOINT_POSITION.topic  # one the recording has
    return [("info", path), ("info", "--json", path), ("export", path, "--channel", channel, "--out", "t.csv"),
            ("run", path, "--stage", "kinematics", "--frames", "3", "--no-view"),
            ("view", path, "--save", "v.rrd", "--no-spawn"),
            ("live", "--source", f"replay:{path}", "--duration", "0.3", "--viewer", "none")]


OPTIONS: list[tuple[tuple[str, ...], str | tuple[str, ...]]] = [
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "nan", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "-1", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "0", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--seed", "-1", "--out", "s.mcap"), "--seed"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "nan", "--out", "s.mcap"), "--stiffness"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--rate-hz", "0", "--out", "s.mcap"), "--rate-hz"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--rate-hz", "inf", "--out", "s.mcap"), "--rate-hz"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--split-s", "-1", "--out", "s"), "--split-s"),
    (("live", "--source", "replay:{bag}", "--duration", "-1", "--viewer", "none"), "--duration"),
    (("live", "--source", "replay:{bag}", "--duration", "nan", "--viewer", "none"), "--duration"),
    (("live", "--source", "replay:{bag}", "--rate", "0", "--viewer", "none"), "--rate"),
    (("live", "--source", "nowhere:{bag}", "--viewer", "none"), "--source"),
    (("run", "{rec}", "--set", "rmr.tau_act=nan", "--no-view"), "tau_act"),
    (("run", "{rec}", "--set", "rmr.tau_act=-1", "--no-view"), "tau_act"),
    (("run", "{rec}", "--set", "rmr.tau_act=0", "--no-view"), "tau_act"),
    (("run", "{rec}", "--set", "rmr.nope=1", "--no-view"), "nope"),
    (("run", "{rec}", "--set", "kinematics.cutoff_hz=abc", "--no-view"), "cutoff_hz"),
    (("run", "{rec}", "--frames", "-3", "--no-view"), "--frames"),
    (("run", "{rec}", "--window-s", "nan", "--no-view"), "--window-s"),
    (("run", "{rec}", "--stage", "nope", "--no-view"), "--stage"),
    (("run", "{rec}", "--model", "nowhere.osim", "--no-view"), "nowhere.osim"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--out", "{dir}"), "--out"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--mark", "abc", "--out", "m.png"), "--mark"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--mark", "nan,10", "--out", "m.png"), "--mark"),
    (("maps", "render", "--ar", "nan", "--activation", "0.1", "--out", "m.png"), "--ar"),
    (("maps", "render", "--ar", "0", "--activation", "1.5", "--out", "m.png"), "--activation"),
    (("view", "{rec}", "--save", "{dir}", "--no-spawn"), "--save"),
    (("export", "{rec}", "--channel", catalogue.MARKERS.topic, "--out", "{dir}"), "--out"),
    (("export", "{rec}", "--channel", "/nope", "--out", "x.csv"), "/nope"),
    (("info", "{dir}"), "{dir}"),
    (("info", "missing.mcap"), "missing.mcap"),
    (("ingest", "seth2019", "--trial", "NOPE", "--out", "o"), "NOPE"),
    (("study", "perturb", "--models", "0", "--seed", "1", "--out", "s"), "--models"),
    (("study", "perturb", "--models", "2", "--seed", "1", "--max-radius", "nan", "--out", "s"), "--max-radius"),
    # Numbers Python's float()/int() take but an option must not: 1_0, Arabic-Indic and full-width digits.
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "1_0", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "\uff13\uff10", "--out", "s.mcap"), "--stiffness"),
    (("live", "--source", "replay:{bag}", "--rate", "\u0661", "--duration", "0.3", "--viewer", "none"), "--rate"),
    (("run", "{rec}", "--frames", "\uff13", "--no-view"), "--frames"),
    (("run", "{rec}", "--set", "rmr.tau_act=0.0_1", "--no-view"), "tau_act"),
    (("run", "{rec}", "--set", "kinematics.cutoff_hz=\u0666", "--no-view"), "cutoff_hz"),
    (("maps", "render", "--ar", "\u0660", "--activation", "0.1", "--out", "m.png"), "--ar"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--mark", "1_0,10", "--out", "m.png"), "--mark"),
    (("study", "perturb", "--models", "1_0", "--seed", "1", "--out", "s"), "--models"),
    # Magnitudes no physical quantity has, where a range belongs.
    (("live", "--source", "replay:{bag}", "--rate", "1e-300", "--duration", "0.3", "--viewer", "none"), "--rate"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "1e308", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "99999999999999999999", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "1e-300", "--out", "s.mcap"), "--duration"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--rate-hz", "1e308", "--out", "s.mcap"), "--rate-hz"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--rate-hz", "1e-300", "--out", "s.mcap"), "--rate-hz"),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--split-s", "1e-300", "--out", "s"), "--split-s"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--window-s", "1e-300", "--no-view"), "--window-s"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--set", "rmr.theta_max_deg=1e308", "--no-view"), "theta_max_deg"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--set", "maps.quantum_pct=1e-300", "--no-view"), "quantum_pct"),
    (("run", "{rec}", "--stage", "kinematics", "--kinematics", "reference", "--set", "kinematics.filter_order=99999999999999999999", "--no-view"), "filter_order"),
    # A setting within its range but beyond the trial: more markers than it has, more than any frame has.
    (("run", "{rec}", "--stage", "kinematics", "--set", "kinematics.min_markers=99", "--no-view"), "kinematics.min_markers=99"),
    (("run", "{rec}", "--stage", "kinematics", "--frames", "3", "--set", "kinematics.min_markers=10", "--no-view"), "min_markers"),
    (("run", "{few}", "--stage", "kinematics", "--frames", "3", "--no-view"), "kinematics.min_markers"),
    (("live", "--source", "replay:{bag}", "--duration", "0.3", "--viewer", "none", "--set", "live.workers=99999999999999999999"), "workers"),
    (("live", "--source", "replay:{bag}", "--duration", "0.3", "--viewer", "none", "--set", "live.rehearse_frames=99999999999999999999"), "rehearse_frames"),
    (("live", "--source", "replay:{bag}", "--duration", "0.3", "--viewer", "none", "--set", "live.realtime_priority=99999999999999999999"), "realtime_priority"),
    (("model", "scale", "--out", "p.osim", "--mass", "1e308"), "--mass"),
    (("model", "scale", "--out", "p.osim", "--mass", "1e-300"), "--mass"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--mark", "1e308,0", "--out", "m.png"), "--mark"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--mark", "0,99999999999999999999", "--out", "m.png"), "--mark"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--threshold", "1e308", "--out", "m.png"), "--threshold"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--threshold", "99999999999999999999", "--out", "m.png"), "--threshold"),
    # --set choices that are no choice, and list values nested past any parser.
    (("run", "{rec}", "--stage", "kinematics", "--kinematics", "reference", "--set", "kinematics.source=bogus", "--no-view"), "source"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--set", "strain.path_model=bogus", "--no-view"), "path_model"),
    (("run", "{rec}", "--stage", "kinematics", "--kinematics", "reference", "--set", "kinematics.scapula_weights={deep}", "--no-view"), "scapula_weights"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--set", "safety.thresholds_pct={deep}", "--no-view"), "thresholds_pct"),
    (("run", "{rec}", "--stage", "rmr", "--kinematics", "reference", "--frames", "3", "--set", "rmr.hanging_free_rows={deep}", "--no-view"), "hanging_free_rows"),
    # An output whose folder is a file, an output that is the command's own input, a replay of a folder that is no bag.
    (("export", "{rec}", "--channel", catalogue.MARKERS.topic, "--out", "{file}/o.csv"), ("--out", "{file}/o.csv")),
    (("export", "{rec}", "--channel", catalogue.MARKERS.topic, "--out", "{file}/o.parquet"), ("--out", "{file}/o.parquet")),
    (("calibrate", "shoulder", "{cal}", "--out", "{file}/n.toml"), ("--out", "{file}/n.toml")),
    (("calibrate", "shoulder", "{cal}", "--out", "{cal}"), "--out"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--out", "{file}/m.png"), ("--out", "{file}/m.png")),
    (("model", "scale", "--out", "{file}/p.osim"), ("--out", "{file}/p.osim")),
    (("ingest", "seth2019", "--trial", TRIAL, "--out", "{file}/sub"), ("--out", "{file}/sub")),
    (("ingest", "ros2", "{bag}", "--out", "{file}/sub"), ("--out", "{file}/sub")),
    (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--out", "{file}/x.mcap"), ("--out", "{file}/x.mcap")),
    (("live", "--source", "replay:{bag}", "--duration", "0.3", "--viewer", "none", "--record", "{file}/x.mcap"), ("--record", "{file}/x.mcap")),
    (("live", "--source", "replay:.", "--duration", "0.3", "--viewer", "none"), ("--source", "replay:.")),
    # A place the system will not write, a name for another format, a calibration that does not move.
    (("export", "{rec}", "--channel", catalogue.MARKERS.topic, "--out", "/proc/o.csv"), "/proc/o.csv"),
    (("maps", "render", "--ar", "0", "--activation", "0.1", "--out", "/proc/m.png"), "/proc/m.png"),
    (("view", "{rec}", "--save", "{file}.txt", "--no-spawn"), ("--save", ".txt")),
    (("calibrate", "shoulder", "{cal}", "--out", "{file}.mcap"), ("--out", ".mcap")),
    (("simulate", "calibration", "--center=-0.8,0,0.55", "--range-deg", "1e-300", "--out", "c.mcap"), "--range-deg"),
]


def _fill(text: str) -> str:
    """An option template's placeholders: the files each option case's folder holds."""
    for key, value in {"{bag}": "bag.mcap", "{rec}": "rec.mcap", "{dir}": "adir", "{file}": "afile", "{cal}": "cal.mcap",
                       "{few}": "few.mcap", "{deep}": DEEP_JSON}.items():
        text = text.replace(key, value)
    return text


def _damage_dataset_file(b: Bases, rng: random.Random) -> tuple[str, str, bytes]:
    """(kind, the dataset file, its content): the model or the IK setup, each valid XML but wrong."""
    setup = "markers/IKSetup_2019.xml"
    kind = rng.choice(["osim-other-xml", "ik-setup-weight-huge"])
    if kind == "osim-other-xml":  # another of the dataset's XML files where the model belongs
        return kind, "model/TSM_subject_noWeight.osim", (b.dataset / setup).read_bytes()
    text = (b.dataset / setup).read_text()
    # A marker task's weight: the coordinate tasks' weights are not read (the project's IK
    # takes the marker weights only), so damage there changes nothing the pipeline uses.
    spots = [i for i in range(len(text)) if text.startswith("<weight>", i)
             and text.rfind("<IKMarkerTask", 0, i) > text.rfind("<IKCoordinateTask", 0, i)]
    at = rng.choice(spots) + len("<weight>")
    end = text.index("</weight>", at)
    return kind, setup, (text[:at] + rng.choice(["1e308", "99999999999999999999", "1e300"]) + text[end:]).encode()


def _damage_bag_yaml(rng: random.Random) -> tuple[str, str]:
    """A bag folder's metadata.yaml nested past any parser's recursion."""
    kind = rng.choice(["deep-flow-list", "deep-block-map", "deep-flow-map"])
    if kind == "deep-flow-list":
        depth = rng.choice([5000, 100000])
        return kind, "rosbag2_bagfile_information: " + "[" * depth + "]" * depth + "\n"
    if kind == "deep-flow-map":
        depth = rng.choice([3000, 50000])
        return kind, "rosbag2_bagfile_information: " + "{a: " * depth + "1" + "}" * depth + "\n"
    depth = rng.choice([1200, 2000])  # each level one space deeper: a few MB at most
    return kind, "".join(" " * i + f"k{i}:\n" for i in range(depth)) + " " * depth + "v: 1\n"


BAG_STORE_KINDS = ["joint-beyond-limit", "db3-truncated", "db3-not-sqlite", "zstd-truncated"]


def _damage_bag_store(b: Bases, folder: Path, rng: random.Random) -> tuple[str, Path]:
    """A copy of a sqlite3 or zstd file-compressed bag folder, damaged: a joint angle far beyond
    the robot's limits (1e300, or a few radians past them) in one JointState, a database cut in
    half or with another file's header, a compressed file cut short. Each is to be refused."""
    kind = rng.choice(BAG_STORE_KINDS)
    source = b.zstd_bag if kind.startswith("zstd") else b.sqlite_bag
    target = folder / source.name
    shutil.copytree(source, target)
    stored = next(p for p in target.iterdir() if p.name != "metadata.yaml")
    data = stored.read_bytes()
    if kind in ("db3-truncated", "zstd-truncated"):
        stored.write_bytes(data[: len(data) // 2])
    elif kind == "db3-not-sqlite":
        stored.write_bytes(b"this is not a database\n" + data[23:])
    else:
        import sqlite3

        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        with sqlite3.connect(stored) as con:
            (topic_id,) = con.execute("SELECT id FROM topics WHERE name = '/lbr/joint_states'").fetchone()
            rows = con.execute("SELECT id, data FROM messages WHERE topic_id = ?", (topic_id,)).fetchall()
            row_id, raw = rng.choice(rows)
            m = store.deserialize_cdr(raw, "sensor_msgs/msg/JointState")
            m.position = m.position.copy()  # rosbags' arrays are views of the payload, read-only
            m.position[rng.randrange(7)] = rng.choice([1e300, -1e300, 7.5, -4.0])
            con.execute("UPDATE messages SET data = ? WHERE id = ?",
                        (bytes(store.serialize_cdr(m, "sensor_msgs/msg/JointState")), row_id))
    return kind, target


RECORDINGS_ENV = "PIPELINE_RECORDINGS"


def _damage_recordings_variable(folder: Path, rng: random.Random) -> tuple[str, str]:
    """(kind, value): the recordings folder's variable naming a file, a path through one, a
    dangling link or a link to itself (each made in ``folder``), relative or absolute."""
    (folder / "afile").write_text("a file, not a folder\n")
    (folder / "dangling").symlink_to(folder / "nowhere")
    (folder / "loop").symlink_to(folder / "loop")
    kind, name = rng.choice([("file", "afile"), ("through-file", "afile/sub"), ("dangling-link", "dangling"),
                             ("looping-link", "loop")])
    return kind, rng.choice([name, str(folder / name)])


# A chunk of a channel the command does not read (the kinematics on the published IK, a view, an
# export of /kinematics/q, info), damaged in the `processed` base: the file's damage all the same.
UNREAD_KINDS = ["fresh-run", "view", "export-other", "info"]
UNREAD_TOPICS = [catalogue.EMG_RAW.topic, catalogue.REFERENCE_RMR['with_gh'].topic, catalogue.REFERENCE_RMR['without_gh'].topic]


def damage_chunk_of(data: bytes, topic: str, rng: random.Random) -> bytes:
    """``data`` with a bit flipped in the compressed payload of one chunk of ``topic``."""
    import io

    from mcap.reader import SeekingReader

    summary = SeekingReader(io.BytesIO(data)).get_summary()
    assert summary is not None
    ids = {cid for cid, ch in summary.channels.items() if ch.topic == topic}
    chunk = rng.choice([c for c in summary.chunk_indexes if ids & set(c.message_index_offsets) and c.compressed_size > 16])
    at = chunk.chunk_start_offset + chunk.chunk_length - rng.randrange(1, chunk.compressed_size)
    return data[:at] + bytes([data[at] ^ (1 << rng.randrange(8))]) + data[at + 1:]


def draw_cases(b: Bases, n: int, seed: int, work: Path) -> list[Case]:
    """``n`` cases drawn from ``seed``, each in its own folder under ``work`` (made here)."""
    rng = random.Random(seed)
    text = {key: TextDamage(fmt, (b.dataset / b.files[key]).read_text().splitlines())
            for key, fmt in (("markers", "trc"), ("emg", "exp"), ("ik", "mot"))}
    weights = {"trc": 0.17, "exp": 0.1, "mot": 0.1, "recording": 0.18, "bag": 0.11, "toml": 0.1, "option": 0.12,
               "crafted": 0.07, "dataset": 0.03, "bagdir": 0.02, "env": 0.02, "unread": 0.03, "bagstore": 0.03}
    families = rng.choices(list(weights), list(weights.values()), k=n)
    options = list(OPTIONS)
    rng.shuffle(options)
    cases = []
    for index, family in enumerate(families):
        folder = work / f"case-{index:04d}"
        folder.mkdir(parents=True)
        env = [("PIPELINE_DATA", str(b.dataset))]
        if family in ("trc", "exp", "mot"):
            key = {"trc": "markers", "exp": "emg", "mot": "ik"}[family]
            kind = rng.choice(text[key].kinds())
            target, extra = _dataset_case(b, folder, key, text[key].make(kind, rng))
            env = list(extra.items())
            argv: tuple[str, ...] = ("ingest", "seth2019", "--trial", TRIAL, "--out", "out")
            names: tuple[str, ...] = (target.name,)
        elif family in ("recording", "bag"):
            kind = rng.choice([k for k in BINARY_KINDS
                               if k not in (RECORDING_ONLY_KINDS if family == "bag" else BAG_ONLY_KINDS)])
            src = rng.choice(b.recordings) if family == "recording" else b.bag
            target = folder / src.name
            _place(target, damage_binary(src.read_bytes(), kind, rng))
            if family == "recording":
                argv = rng.choice(_recording_commands(target.name, folder))
            else:
                argv = rng.choice([("ingest", "ros2", target.name, "--out", "out"),
                                   ("live", "--source", f"replay:{target.name}", "--duration", "0.3", "--viewer", "none")])
            names = (target.name,)
        elif family == "toml":
            kind, content, key = _damage_toml(b.session, rng)
            target = folder / "session.toml"
            _place(target, content)
            shutil.copyfile(b.bag, folder / "bag.mcap")
            argv = rng.choice([("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--config", "session.toml", "--duration", "3", "--out", "s.mcap"),
                               ("ingest", "ros2", "bag.mcap", "--config", "session.toml", "--out", "out"),
                               ("live", "--source", "replay:bag.mcap", "--config", "session.toml", "--duration", "0.3",
                                "--viewer", "none"),
                               ("calibrate", "shoulder", "cal.mcap", "--config", "session.toml", "--out", "new.toml")])
            if argv[0] == "calibrate":
                shutil.copyfile(b.calibration, folder / "cal.mcap")
            names = (target.name,) if not key else (key,)
        elif family == "option":  # names: the one or more an error may name
            if not options:
                options = list(OPTIONS)
            template, name = options.pop()
            (folder / "adir").mkdir()
            (folder / "afile").write_text("a file, not a folder\n")
            shutil.copyfile(b.recordings[0], folder / "rec.mcap")
            shutil.copyfile(b.bag, folder / "bag.mcap")
            if any("{cal}" in a for a in template):
                shutil.copyfile(b.calibration, folder / "cal.mcap")
            if any("{few}" in a for a in template):
                shutil.copyfile(b.few, folder / "few.mcap")
            argv = tuple(_fill(a) for a in template)
            kind = " ".join(template)
            names = tuple(_fill(n) for n in ((name,) if isinstance(name, str) else name))
        elif family == "crafted":
            kind = rng.choice(CRAFTED_KINDS)
            src, content, commands = craft_recording(b, kind, rng)
            target = folder / src.name
            _place(target, content)
            argv = rng.choice(commands)
            names = (target.name,)
        elif family == "dataset":
            kind, rel, content = _damage_dataset_file(b, rng)
            target, extra = _dataset_case(b, folder, rel, content)
            env = list(extra.items())
            argv = ("ingest", "seth2019", "--trial", TRIAL, "--out", "out")
            names = (target.name,)
        elif family == "env":
            kind, value = _damage_recordings_variable(folder, rng)
            env.append((RECORDINGS_ENV, value))
            argv = rng.choice([("run", "--stage", "kinematics", "--frames", "3", "--no-view"),
                               ("ingest", "seth2019", "--trial", TRIAL), ("validate", "ik", "--trial", TRIAL)])
            names = (RECORDINGS_ENV,)
        elif family == "unread":
            kind = rng.choice(UNREAD_KINDS)
            target = folder / b.processed.name
            topic = rng.choice(UNREAD_TOPICS)
            _place(target, damage_chunk_of(b.processed.read_bytes(), topic, rng))
            argv = {"fresh-run": ("run", target.name, *FRESH_KINEMATICS),
                    "view": ("view", target.name, "--save", "v.rrd", "--no-spawn"),
                    "export-other": ("export", target.name, "--channel", catalogue.Q.topic, "--out", "q.csv"),
                    "info": ("info", target.name)}[kind]
            kind = f"{kind}-{topic.strip('/').replace('/', '-')}"
            names = (target.name,)
        elif family == "bagstore":
            kind, target = _damage_bag_store(b, folder, rng)
            argv = rng.choice([("ingest", "ros2", target.name, "--out", "out"),
                               ("live", "--source", f"replay:{target.name}", "--duration", "0.3", "--viewer", "none")])
            names = (target.name,)
        elif family == "bagdir":
            kind, content = _damage_bag_yaml(rng)
            target = folder / b.bag_folder.name
            shutil.copytree(b.bag_folder, target)
            (target / "metadata.yaml").write_text(content)
            argv = rng.choice([("ingest", "ros2", target.name, "--out", "out"),
                               ("live", "--source", f"replay:{target.name}", "--duration", "0.3", "--viewer", "none")])
            names = ("metadata.yaml",)
        else:
            raise ValueError(family)
        cases.append(Case(f"{family}/{kind}", argv, names, str(folder), tuple(env)))
    return cases


# (setting, value): sizes beyond any session's, each given where a range belongs.
MAGNITUDES: list[tuple[str, float | int]] = [
    ("rate_hz", 1e308), ("rate_hz", 1e-300), ("rate_hz", 99999999999999999999), ("max_gap_s", 1e-300),
    ("angle_jerk_psd", 1e308), ("angle_jerk_psd", 1e-300), ("wrench_accel_psd", 1e308), ("wrench_accel_psd", 1e-300),
    ("angle_noise_rad", 1e308), ("angle_noise_rad", 1e-300), ("shoulder_in_base", 1e308), ("shoulder_in_base", 1e300),
    ("flange_to_elbow", 1e308), ("flange_to_elbow", 99999999999999999999), ("shoulder_rotation_x_deg", 1e308),
    ("shoulder_rotation_x_deg", 99999999999999999999)]


def _damage_toml(settings: dict, rng: random.Random) -> tuple[str, bytes | str, str]:
    """(kind, content, the key the error must name or "" for the file)."""
    kind = rng.choice(["wrong-type", "non-finite", "unknown-key", "wrong-length", "syntax", "binary", "utf-16", "folder",
                       "bool-for-number", "out-of-range", "magnitude", "deep-array", "deep-table"])
    doc = dict(settings)
    numbers = [k for k, v in doc.items() if isinstance(v, float)]
    if kind == "magnitude":  # no physical quantity of the session is this large or this small
        key, bad = rng.choice(MAGNITUDES)
        doc[key] = [0.0, bad, 0.0] if isinstance(doc[key], list) else bad
        return kind, _toml(doc).encode(), key
    if kind in ("deep-array", "deep-table"):  # a setting's value nested past any parser's recursion
        key = rng.choice(["shoulder_in_base", "flange_to_elbow", "humerus_in_flange"])
        depth = rng.choice([3000, 5000, 100000])
        value = "[" * depth + "]" * depth if kind == "deep-array" else "{ a = " * depth + "1" + " }" * depth
        text = "".join(line for line in _toml(doc).splitlines(True) if not line.startswith(key + " "))
        return kind, (text + f"{key} = {value}\n").encode(), "session.toml"
    if kind == "wrong-type":
        key = rng.choice(list(doc))
        v = doc[key]
        doc[key] = {"str": 1.5, "float": "0.05", "bool": "yes", "list": "1, 2, 3", "dict": "5 %"}[type(v).__name__]
    elif kind == "bool-for-number":
        key = rng.choice(numbers)
        doc[key] = True
    elif kind == "non-finite":
        key = rng.choice(numbers + ["shoulder_in_base", "flange_to_elbow"])
        bad = rng.choice([float("nan"), float("inf"), float("-inf")])
        doc[key] = [0.0, bad, 0.0] if isinstance(doc[key], list) else bad
    elif kind == "out-of-range":
        key = rng.choice(["max_gap_s", "rate_hz", "angle_noise_rad", "wrench_noise", "angle_jerk_psd", "wrench_accel_psd",
                          "stiffness_n_per_m"])
        doc[key] = rng.choice([-1.0, -0.05]) if key != "max_gap_s" else rng.choice([-1.0, 0.0])
    elif kind == "unknown-key":
        key = "max_gap"
        doc[key] = 0.05
    elif kind == "wrong-length":
        key = rng.choice(["shoulder_in_base", "flange_to_elbow", "humerus_in_flange"])
        doc[key] = doc[key][:2]
    else:
        text = _toml(doc)
        if kind == "syntax":
            return kind, text[: rng.randrange(10, len(text) // 2)].encode() + b" = = [\n", ""
        if kind == "binary":
            return kind, b"\x00\xff\xfe" + rng.randbytes(100), ""
        if kind == "utf-16":
            return kind, text.encode("utf-16"), ""
        return kind, "folder", ""
    return kind, _toml(doc).encode(), key


# --- the whole run --------------------------------------------------------------------------


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        c: dict[str, int] = {}
        for o in self.outcomes:
            c[o.verdict] = c.get(o.verdict, 0) + 1
        return dict(sorted(c.items(), key=lambda kv: (kv[0] != CLEAN, kv[0])))

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.verdict != CLEAN]

    def families(self) -> dict[str, tuple[int, int]]:
        f: dict[str, list[int]] = {}
        for o in self.outcomes:
            got = f.setdefault(o.case.kind.split("/")[0], [0, 0])
            got[0] += 1
            got[1] += o.verdict == CLEAN
        return {k: (v[0], v[1]) for k, v in sorted(f.items())}

    def kinds(self) -> dict[str, dict[str, int]]:
        """Each kind's verdicts: the counts a merge is checked against, kind by kind."""
        k: dict[str, dict[str, int]] = {}
        for o in self.outcomes:
            got = k.setdefault(o.case.kind, {})
            got[o.verdict] = got.get(o.verdict, 0) + 1
        return dict(sorted(k.items()))


def fuzz(n: int, seed: int, root: Path, workers: int = 2, timeout_s: float = TIMEOUT_S,
         on_outcome: Callable[[Outcome], None] | None = None) -> Report:
    bases = build_bases(root / "bases")
    work = root / f"cases-{seed}"
    shutil.rmtree(work, ignore_errors=True)
    cases = draw_cases(bases, n, seed, work)
    pool = Pool(workers, timeout_s)
    try:
        return Report(pool.run(cases, on_outcome))
    finally:
        pool.close()


def _print_failure(o: Outcome) -> None:
    if o.verdict != CLEAN:
        print(f"{o.verdict:15s} {o.case.kind:40s} pipeline {' '.join(o.case.argv)}\n    {o.err[:300]}", flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.fuzzing", description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--root", help="where the bases and cases go (default: a temporary folder)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.root or tmp)
        t0 = time.perf_counter()
        report = fuzz(args.cases, args.seed, root, args.workers, on_outcome=None if args.json else _print_failure)
        wall = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"cases": len(report.outcomes), "seed": args.seed, "wall_s": round(wall, 1),
                          "counts": report.counts(), "families": report.families(), "kinds": report.kinds()},
                         indent=2, ensure_ascii=False))
    else:
        print(f"{len(report.outcomes)} cases (seed {args.seed}) in {wall:.0f} s: {report.counts()}")
        for fam, (tried, clean) in report.families().items():
            print(f"  {fam:10s} {clean}/{tried} clean")
    return 0 if not report.failures() else 1


if __name__ == "__main__":
    sys.exit(main())
