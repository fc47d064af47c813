"""``pipeline bench session``: every command of a session's processing, each in its own process,
with its wall time, CPU time, peak memory and the sizes of the files it leaves.

A session is simulated (``simulate session``), or taken from a bag, then processed the way a user
does, one command after another: ``ingest ros2``, ``run --stage NAME --no-view`` for each stage in
pipeline order (each brings only that stage, its upstream being fresh already), ``view
--no-spawn --save``, ``info --json`` and ``export``. Each command is a fresh interpreter started
from the project root, so its figures are the command's own, imports included.

Per command: ``wall_s``, ``cpu_s``, ``peak_rss_mb`` and ``peak_tree_mb``, as
:mod:`pipeline.reports.bench.measure` measures them (MB are 1e6 bytes).

``--baseline REV`` runs the same commands with another revision's code (from ``git archive``, in
a temporary folder), on its own recording ingested from the same bag, alternating with ours
command by command so both meet the same machine load.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.models import data, model
from pipeline.reports.bench.measure import MB, SAMPLE_INTERVAL_S, Measurement, measure, tree_rss_bytes
from pipeline.errors import PipelineError

__all__ = ["MB", "SAMPLE_INTERVAL_S", "Code", "Measurement", "baseline", "bench", "measure", "ours",
           "session_commands", "stage_names", "table", "tree_rss_bytes"]

ACTIVATION = catalogue.ACTIVATION.topic  # the channel `export` writes
FRAMES_TOPIC = catalogue.Q.topic  # one message a frame
SIMULATE = "simulate"
INGEST = "ingest"
VIEW = "view"

Progress = Callable[[str], None]


# --- whose code runs the commands --------------------------------------------------------


@dataclass(frozen=True)
class Code:
    """The code the commands run: the project itself, or a revision's tree (``git archive``).

    Each command runs with ``cwd=root``, so the code's relative defaults resolve as they do for
    a user in that tree.
    """

    label: str  # "ours" or "baseline"
    root: Path
    revision: str | None = None  # the commit, for a baseline

    def argv(self, args: Sequence[str]) -> list[str]:
        if self.revision is None:
            return [sys.executable, "-m", "pipeline", *args]
        # The installed project (an editable install of our tree) must not shadow the
        # revision's packages: its tree goes first on the path, for it and its spawned workers.
        boot = f"import sys; sys.path.insert(0, {str(self.root)!r}); from pipeline.cli import main; sys.exit(main())"
        return [sys.executable, "-c", boot, *args]


def ours() -> Code:
    return Code("ours", data.REPO_ROOT)


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(data.REPO_ROOT), *args], capture_output=True, text=True)


@contextlib.contextmanager
def baseline(rev: str, option: str = "--baseline") -> Iterator[Code]:
    """Revision ``rev`` of this repository extracted into a temporary folder (removed after).

    ``git archive`` leaves the repository's state (worktrees, index) untouched.
    """
    found = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    if found.returncode != 0:
        raise PipelineError(f"option {option} {rev}: not a revision of the repository {data.REPO_ROOT}")
    commit = found.stdout.strip()
    with tempfile.TemporaryDirectory(prefix=f"bench-baseline-{commit[:10]}-") as tmp:
        proc = subprocess.Popen(["git", "-C", str(data.REPO_ROOT), "archive", "--format=tar", commit],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdout is not None
        with tarfile.open(fileobj=proc.stdout, mode="r|") as archive:
            archive.extractall(tmp, filter="data")
        _, error = proc.communicate()
        if proc.returncode != 0:
            raise PipelineError(f"option {option} {rev}: git archive failed: {error.decode(errors='replace').strip()}")
        yield Code("baseline", Path(tmp), commit)


def against_revision(rev: str, argv: list[str], progress: Callable[[str], None] | None = None) -> dict:
    """``pipeline bench live ARGV --no-baseline --json`` with our code and with revision ``rev``'s,
    one after the other in this run, each in a fresh process (the revision's own tree first on
    its path); the report has both under ``ours`` and ``revision`` with the ratios of their p99
    latency and of their skipped frames. What a refactoring must not cost live mode."""
    args = ["bench", "live", *argv, "--no-baseline", "--json"]
    runs: dict[str, dict] = {}
    with baseline(rev, "--baseline-rev") as theirs:
        for code in (ours(), theirs):
            label = "ours" if code.revision is None else "revision"
            if progress:
                progress(f"bench live ({label}{'' if code.revision is None else ' ' + code.revision[:10]}) ...")
            # As bench session's: the revision's tree is elsewhere, its data locator must be told.
            env = {**os.environ, data.ENV_VAR: str(data.root())}
            env.pop("PIPELINE_PROGRESS", None)
            done = subprocess.run(code.argv(args), capture_output=True, text=True, cwd=code.root, env=env)
            if done.returncode != 0:
                last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
                raise PipelineError(f"option --baseline-rev {rev}: bench live with {label} code failed: {last}")
            runs[label] = json.loads(done.stdout)
    report: dict[str, Any] = {"revision": theirs.revision, "ours": runs["ours"], "baseline_revision": runs["revision"]}
    a, b = runs["ours"], runs["revision"]
    if a.get("p99_ms") and b.get("p99_ms"):
        report["ratio_p99_ours_over_revision"] = a["p99_ms"] / b["p99_ms"]
    report["skipped"] = {"ours": a.get("skipped"), "revision": b.get("skipped")}
    return report


# --- a session's commands ----------------------------------------------------------------


def stage_names() -> list[str]:
    """The registered stages in pipeline order (the runner's topological order)."""
    import stages

    from pipeline.runner import run as runner

    return [s.name for s in runner.order(stages.registry())]


def recording_for(bag: Path, folder: Path) -> Path:
    """Where ``ingest ros2 BAG --out FOLDER`` writes the recording."""
    from pipeline.sources import ros2

    return folder / f"{ros2.recording_name(bag)}.mcap"


def session_commands(bag: Path, folder: Path, stages: Sequence[str]) -> list[tuple[str, list[str]]]:
    """(name, arguments) of each command after the simulation, in order; files go to ``folder``."""
    rec = recording_for(bag, folder)
    return [(INGEST, ["ingest", "ros2", str(bag), "--out", str(folder)]),
            *[(f"run {name}", ["run", str(rec), "--stage", name, "--no-view"]) for name in stages],
            (VIEW, ["view", str(rec), "--no-spawn", "--save", str(rec.with_suffix(".rrd"))]),
            ("info", ["info", str(rec), "--json"]),
            ("export", ["export", str(rec), "--channel", ACTIVATION, "--out", str(folder / "activation.parquet")])]


def ingest_to_view(names: Sequence[str]) -> list[str]:
    """The commands that make a session's results, from ingest through the view."""
    return list(names[names.index(INGEST):names.index(VIEW) + 1])


def _slug(name: str) -> str:
    return name.replace(" ", "-")


def _size_mb(path: Path) -> float:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / MB
    return path.stat().st_size / MB


def _session_model(recording: Path) -> str | None:
    """The strain-table model (``no-load``/``2kg``) of a recording, from its metadata record
    read through the MCAP summary (no message is read); None if it does not say."""
    from mcap.reader import make_reader

    try:
        with open(recording, "rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == "recording" and "model_file" in record.metadata:
                    return "2kg" if record.metadata["model_file"] == model.MODEL_2KG else "no-load"
    except Exception:  # an unreadable summary: warm both tables up instead
        return None
    return None


@dataclass
class _Run:
    """One code's pass over the session: its folder, its measurements in order."""

    code: Code
    folder: Path
    commands: list[tuple[str, list[str]]]
    measured: dict[str, tuple[Measurement, list[str]]] = field(default_factory=dict)
    warmup_s: float = 0.0
    warmup_note: str = ""


class _Bench:
    def __init__(self, env: Mapping[str, str], progress: Progress):
        self.env, self.progress = env, progress

    def run(self, run: _Run, name: str, args: list[str]) -> Measurement:
        logs = run.folder / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        m = measure(run.code.argv(args), cwd=run.code.root, env=self.env,
                    stdout=logs / f"{_slug(name)}.out", stderr=logs / f"{_slug(name)}.err")
        if m.exit_code != 0:
            raise PipelineError(f"bench session: command `{name}` ({run.code.label}) failed with exit code "
                                f"{m.exit_code}: {m.stderr_tail or 'no message'} (logs in {logs})")
        run.measured[name] = (m, args)
        self.progress(f"{run.code.label:8s} {name:16s} {m.wall_s:8.2f} s wall {m.cpu_s:8.2f} s CPU "
                      f"{m.peak_rss_mb:7.0f} MB peak RSS {m.peak_tree_mb:7.0f} MB peak tree")
        return m

    def warm_up(self, run: _Run, recording: Path) -> None:
        """Build (or load) the strain tables the stages will use, unmeasured: a one-time cost
        per machine and model, not per session."""
        which = _session_model(recording)
        start = time.perf_counter()
        notes = []
        for m in ([which] if which else ["no-load", "2kg"]):
            result = measure(run.code.argv(["maps", "build", "--model", m]), cwd=run.code.root, env=self.env)
            if result.exit_code != 0:  # an old revision may lack the command: then its stage builds them
                notes.append(f"maps build --model {m} failed ({result.stderr_tail}): the stages build the tables")
        run.warmup_s = time.perf_counter() - start
        run.warmup_note = "; ".join(notes)


def _command_dict(m: Measurement, args: list[str], session_s: float) -> dict:
    return {"wall_s": round(m.wall_s, 4), "cpu_s": round(m.cpu_s, 4), "peak_rss_mb": round(m.peak_rss_mb, 1),
            "peak_tree_mb": round(m.peak_tree_mb, 1), "per_session_s": round(m.wall_s / session_s, 5),
            "args": ["pipeline", *args]}


def _frames_and_span(info_json: Path) -> tuple[int, float]:
    """(message count, end - start seconds) of the frames channel in `info --json` output."""
    try:
        info = json.loads(info_json.read_text())
        channel = next(c for c in info["channels"] if c["topic"] == FRAMES_TOPIC)
        return int(channel["count"]), float(channel["end"]) - float(channel["start"])
    except (ValueError, KeyError, TypeError, StopIteration) as exc:
        raise PipelineError(f"{info_json}: `pipeline info --json` output has no {FRAMES_TOPIC} count "
                            f"({type(exc).__name__})") from None


def _report(run: _Run, session_s: float | None, bag: Path) -> dict:
    frames, span_s = _frames_and_span(run.folder / "logs" / "info.out")
    session_s = session_s or span_s
    if session_s <= 0:
        raise PipelineError(f"{bag}: the session spans {span_s:g} s of {FRAMES_TOPIC}: too short to bench")
    names = [n for n in run.measured]
    rec = recording_for(bag, run.folder)
    total = sum(run.measured[n][0].wall_s for n in ingest_to_view(names))
    return {
        "code": run.code.label if run.code.revision is None else run.code.revision,
        "frames": frames,
        "session_s": session_s,
        "commands": {n: _command_dict(m, args, session_s) for n, (m, args) in run.measured.items()},
        "ingest_to_view_s": round(total, 4),
        "ingest_to_view_per_session_s": round(total / session_s, 5),
        "recording_mb": round(_size_mb(rec), 3),
        "rrd_mb": round(_size_mb(rec.with_suffix(".rrd")), 3),
        "export_mb": round(_size_mb(run.folder / "activation.parquet"), 3),
        "bag_mb": round(_size_mb(bag), 3),
        "strain_tables_warmup_s": round(run.warmup_s, 2),
        **({"warmup_note": run.warmup_note} if run.warmup_note else {}),
    }


def _ratios(ours_report: dict, base: dict) -> dict:
    def ratio(a: float, b: float) -> float | None:
        return round(a / b, 4) if b else None

    out = {}
    for name, mine in ours_report["commands"].items():
        theirs = base["commands"].get(name)
        if theirs:
            out[name] = {"wall": ratio(mine["wall_s"], theirs["wall_s"]), "cpu": ratio(mine["cpu_s"], theirs["cpu_s"]),
                         "peak_rss": ratio(mine["peak_rss_mb"], theirs["peak_rss_mb"]),
                         "peak_tree": ratio(mine["peak_tree_mb"], theirs["peak_tree_mb"])}
    return out


def median_report(reports: Sequence[dict]) -> dict:
    """Passes of one code over the same session as one report: each command's median wall and
    CPU time and peak memory over the passes that ran it, with every pass's wall time
    (``wall_s_passes``); the sizes are the first pass's. One pass is returned as it is."""
    if len(reports) == 1:
        return reports[0]
    out = {**reports[0], "passes": len(reports)}
    commands = {}
    for name, first in reports[0]["commands"].items():
        runs = [r["commands"][name] for r in reports if name in r["commands"]]
        merged = {**first, **{key: round(float(np.median([c[key] for c in runs])), 4)
                              for key in ("wall_s", "cpu_s", "peak_rss_mb", "peak_tree_mb")}}
        merged["per_session_s"] = round(merged["wall_s"] / out["session_s"], 5)
        merged["wall_s_passes"] = [c["wall_s"] for c in runs]
        commands[name] = merged
    out["commands"] = commands
    total = sum(commands[n]["wall_s"] for n in ingest_to_view(list(commands)))
    out["ingest_to_view_s"] = round(total, 4)
    out["ingest_to_view_per_session_s"] = round(total / out["session_s"], 5)
    return out


def bench(duration_s: float, rate_hz: float, bag: Path | None = None, keep: Path | None = None,
          baseline_rev: str | None = None, progress: Progress | None = None, repeat: int = 1) -> dict:
    """Simulate (or take ``bag``) and process a session command by command, measuring each.

    ``duration_s``/``rate_hz``: the simulated session's length (s) and controller rate (Hz);
    ignored with ``bag``, whose length is then the span of its ``/kinematics/q``. ``keep``: an
    empty (or new) folder that keeps every file and each command's stdout/stderr under
    ``logs/``; default a temporary folder, removed after. ``baseline_rev``: also run the same
    commands with that revision's code (see the module's description). ``repeat``: passes over
    the session (each code's commands interleaved as in one pass), reported as their medians
    (:func:`median_report`): a VM's run-to-run noise is larger than the differences looked for.

    Returns the report: ``frames``, ``commands`` ({name: {wall_s, cpu_s, peak_rss_mb,
    peak_tree_mb, per_session_s, args}}), ``recording_mb``, ``rrd_mb``, ``bag_mb``,
    ``ingest_to_view_s``, ``session_s``, ...; with a baseline also ``baseline`` (the same for
    its code) and ``ratios`` ({name: {wall, cpu, peak_rss, peak_tree}}, ours / baseline).
    """
    progress = progress or (lambda text: None)
    if not 1 <= repeat <= 20:
        raise PipelineError(f"option --repeat {repeat}: expected 1 to 20 passes")
    if bag is None and (not duration_s > 0 or not rate_hz > 0):
        raise PipelineError(f"options --duration {duration_s:g} and --rate-hz {rate_hz:g}: both must be positive")
    if bag is not None:
        bag = Path(bag).resolve()
        if not bag.exists():
            raise PipelineError(f"option --bag {bag}: no such file or folder")
    if keep is not None:
        keep = Path(keep).resolve()
        if keep.exists() and (not keep.is_dir() or any(keep.iterdir())):
            raise PipelineError(f"option --keep {keep}: must be a new or empty folder (a recording already there "
                                "would be reused, not measured)")
    # Both codes find the dataset where ours does: a revision's tree in a temporary folder has
    # no dataset beside it, so the locator's repository-relative default would miss it.
    env = {**os.environ, data.ENV_VAR: str(data.root())}
    env.pop("PIPELINE_PROGRESS", None)  # no progress bars in the logs
    stages = stage_names()
    with contextlib.ExitStack() as stack:
        folder = keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-session-")))
        folder.mkdir(parents=True, exist_ok=True)
        codes = [ours()]
        if baseline_rev is not None:
            codes.append(stack.enter_context(baseline(baseline_rev)))
            progress(f"baseline: {baseline_rev} = {codes[1].revision}, extracted to {codes[1].root}")
        runner = _Bench(env, progress)
        session_s: float | None = None
        simulated = _Run(codes[0], folder, [])
        if bag is None:
            bag = folder / "bags" / "session.mcap"
            bag.parent.mkdir(parents=True, exist_ok=True)
            runner.run(simulated, SIMULATE, ["simulate", "session", "--exercise", "abduction", "--stiffness", "30",
                                             "--duration", f"{duration_s:g}", "--rate-hz", f"{rate_hz:g}",
                                             "--out", str(bag)])
            session_s = float(duration_s)
        passes: list[list[_Run]] = []
        for r in range(repeat):
            # Each pass its own files (a stage fresh from the pass before would be skipped, not timed).
            here = folder if r == 0 else folder / f"repeat-{r + 1}"
            runs = [_Run(codes[0], here, [])] + [_Run(code, here / code.label, []) for code in codes[1:]]
            if r == 0:
                runs[0].measured.update(simulated.measured)
            for run in runs:
                run.folder.mkdir(parents=True, exist_ok=True)
                run.commands = session_commands(bag, run.folder, stages)
            if repeat > 1:
                progress(f"pass {r + 1} of {repeat}")
            # Command by command, ours then the baseline's, so both meet the same machine load.
            for i, (name, _) in enumerate(runs[0].commands):
                for run in runs:
                    runner.run(run, name, run.commands[i][1])
                    if name == INGEST:
                        runner.warm_up(run, recording_for(bag, run.folder))
            passes.append(runs)
        report = median_report([_report(p[0], session_s, bag) for p in passes])
        if keep is not None:
            report["folder"] = str(folder)
        if len(codes) > 1:
            report["baseline"] = median_report([_report(p[1], session_s, bag) for p in passes])
            report["ratios"] = _ratios(report, report["baseline"])
            if report["baseline"]["ingest_to_view_s"]:
                report["ingest_to_view_ratio"] = round(report["ingest_to_view_s"] / report["baseline"]["ingest_to_view_s"], 4)
    return report


# --- the table -----------------------------------------------------------------------------


def table(report: dict):
    """The report as a rich table (and a line of sizes below it), ours beside the baseline's."""
    from rich.table import Table

    base = report.get("baseline")
    session_s = report["session_s"]
    title = f"bench session: {report['frames']} frames, {session_s:g} s session"
    if base:
        title += f"; ours vs baseline {base['code'][:10]} (ratio = ours / baseline)"
    columns = ["command", "wall s", "CPU s", "peak RSS MB", "peak tree MB", "wall / session"]
    if base:
        columns = ["command", "wall s", "base wall s", "wall x", "CPU s", "base CPU s", "peak RSS MB",
                   "base RSS MB", "RSS x", "peak tree MB", "base tree MB", "tree x", "wall / session"]
    t = Table(*columns, title=title, title_justify="left", box=None)

    def cells(name: str, mine: dict | None, theirs: dict | None) -> list[str]:
        def f(d: dict | None, key: str, fmt: str) -> str:
            return "-" if not d or d.get(key) is None else format(d[key], fmt)

        def x(key: str) -> str:
            if not mine or not theirs or not theirs.get(key):
                return "-"
            return f"{mine[key] / theirs[key]:.2f}"

        if not base:
            return [name, f(mine, "wall_s", ".2f"), f(mine, "cpu_s", ".2f"), f(mine, "peak_rss_mb", ".0f"),
                    f(mine, "peak_tree_mb", ".0f"), f(mine, "per_session_s", ".3f")]
        return [name, f(mine, "wall_s", ".2f"), f(theirs, "wall_s", ".2f"), x("wall_s"), f(mine, "cpu_s", ".2f"),
                f(theirs, "cpu_s", ".2f"), f(mine, "peak_rss_mb", ".0f"), f(theirs, "peak_rss_mb", ".0f"),
                x("peak_rss_mb"), f(mine, "peak_tree_mb", ".0f"), f(theirs, "peak_tree_mb", ".0f"),
                x("peak_tree_mb"), f(mine, "per_session_s", ".3f")]

    for name, mine in report["commands"].items():
        t.add_row(*cells(name, mine, (base or {}).get("commands", {}).get(name)))
    total = {"wall_s": report["ingest_to_view_s"], "per_session_s": report["ingest_to_view_per_session_s"]}
    t.add_row(*cells("ingest..view", total, {"wall_s": base["ingest_to_view_s"]} if base else None))

    def sizes(r: dict) -> str:
        return (f"recording {r['recording_mb']:.2f} MB, .rrd {r['rrd_mb']:.2f} MB, export {r['export_mb']:.2f} MB, "
                f"bag {r['bag_mb']:.2f} MB")

    lines = [f"sizes: {sizes(report)}"]
    if base:
        lines.append(f"baseline sizes: {sizes(base)}")
    lines.append("peak RSS: the largest of the process and the children it waited for; peak tree: the summed "
                 f"memory of the process and its children, sampled every {SAMPLE_INTERVAL_S * 1e3:.0f} ms")
    if "folder" in report:
        lines.append(f"files and logs kept in {report['folder']}")
    return t, lines
