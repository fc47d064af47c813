"""The stage runner: dependency order, freshness from provenance, progress, atomic appends.

A stage is *fresh* in a recording when the provenance it left there matches what it would
record now: same code version, same parameter digest, same digests of every channel it reads
(and of the recording's metadata), and its outputs still present with the digests it wrote.
A fresh stage is skipped. A stale one is recomputed; its downstream stages then see changed
input digests and are recomputed in turn. Digests are of content, so an upstream recompute that
reproduces the same channels leaves its downstream fresh (early cut-off).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence


from pipeline.models import model_input
from pipeline.store import provenance
from pipeline.runner import resources as stage_resources
from pipeline.store.channel import Channel
from pipeline.errors import FileError, OptionError, ParameterError, PipelineError
from pipeline.recording import Provenance, Recording, locked, stage_writer
from pipeline.runner.decoded import DECODED, Decoded
from pipeline.runner.parameters import override_params
from pipeline.safety import SafetyError
from pipeline.runner.stage import Extent, Sink, SinkContext, Stage, StageContext, Window
from pipeline.store.provenance import params_dict

ALL = "all"


@dataclass(frozen=True)
class StageResult:
    recording: Path
    stage: str
    status: str  # "ran" | "fresh" | "n/a" (the stage does not apply to the recording)
    seconds: float
    reason: str = ""
    warnings: tuple[str, ...] = ()  # what the stage handed over with ctx.warn


def order(stages: Sequence[Stage]) -> list[Stage]:
    """Topological order of the stages (a stage after every stage whose channels it reads).

    Ties keep the registry's order, so the order is stable and readable.
    """
    producers: dict[str, Stage] = {}
    for s in stages:
        for topic in s.writes:
            if topic in producers:
                raise PipelineError(f"channel {topic} is written by both stage {producers[topic].name} and {s.name}")
            producers[topic] = s
    deps = {s.name: {producers[t].name for t in s.inputs if t in producers} - {s.name} for s in stages}
    done: list[Stage] = []
    remaining = list(stages)
    while remaining:
        ready = [s for s in remaining if deps[s.name] <= {d.name for d in done}]
        if not ready:
            raise PipelineError("stage dependencies form a cycle: " + ", ".join(s.name for s in remaining))
        done.append(ready[0])
        remaining.remove(ready[0])
    return done


def plan(stages: Sequence[Stage], target: str) -> list[Stage]:
    """The stages to consider for ``--stage target``: all of them, or target and its upstream."""
    ordered = order(stages)
    if target == ALL:
        return ordered
    by_name = {s.name: s for s in ordered}
    if target not in by_name:
        known = ", ".join(by_name) or "none registered"
        raise OptionError("--stage", f"unknown stage {target!r} (stages: {known}, or 'all')")
    producers = {t: s for s in ordered for t in s.writes}
    needed = {target}
    for s in reversed(ordered):
        if s.name in needed:
            needed |= {producers[t].name for t in s.inputs if t in producers}
    return [s for s in ordered if s.name in needed]


def input_digests(rec: Recording, stage: Stage | Sink) -> dict[str, str]:
    if isinstance(stage, Stage) and stage.check is not None:  # before any resource: name the channel
        try:
            stage.check(rec.topics, stage.params)
        except PipelineError as exc:
            raise exc.within(rec.path) from None
    digests = {"@recording": rec.metadata_digest()}
    for topic in stage.reads:
        digests[topic] = rec.info(topic).digest  # raises a clear error when missing
    for topic in stage.optional_reads:
        digests[topic] = rec.info(topic).digest if topic in rec else "absent"
    given = dict(getattr(stage, "resource_params", ()))
    for name in stage.resources:
        digests[f"@resource/{name}"] = stage_resources.key(name, rec.recording_metadata, given.get(name))
    return digests


def stage_params(stage: Stage | Sink) -> dict[str, object]:
    """The parameters a stage's provenance records: its own, and its resources' where not their
    defaults (:func:`pipeline.runner.resources.recorded`)."""
    return {**params_dict(stage.params), **stage_resources.recorded(getattr(stage, "resource_params", ()))}


def params_digest(stage: Stage | Sink) -> str:
    return provenance.params_digest(stage.name, stage_params(stage))


def staleness(rec: Recording, stage: Stage) -> str:
    """Why the stage must run on this recording, or "" when it is fresh."""
    prov = rec.provenance(stage.name)
    return _provenance_differs(rec, stage, prov) or _outputs_differ(rec, stage, prov)


def _provenance_differs(rec: Recording, stage: Stage | Sink, prov: Provenance | None) -> str:
    if prov is None:
        return "never run"
    if prov.code_version != stage.code_version:
        return f"code changed ({prov.code_version} -> {stage.code_version})"
    if prov.params_digest != params_digest(stage):
        return "parameters changed"
    current = input_digests(rec, stage)
    changed = sorted(t for t in set(current) | set(prov.inputs) if current.get(t) != prov.inputs.get(t))
    if changed:
        return "input changed: " + ", ".join(changed)
    return ""


def _outputs_differ(rec: Recording, stage: Stage, prov: Provenance | None) -> str:
    if prov is None:
        return "never run"
    for topic, digest in prov.outputs.items():
        if topic not in rec:
            return f"output {topic} missing"
        if rec.info(topic).digest != digest:
            return f"output {topic} altered"
    if set(prov.outputs) != set(stage.writes):
        return "outputs differ from the stage's declaration"
    return ""


ProgressFactory = Callable[[str], Callable[[int, int], None]]


def _apply(stage: Stage, channels: Mapping[str, Channel], meta: Mapping[str, str],
           progress: Callable[[int, int], None] | None, warnings: list[str] | None,
           provided: Mapping[str, object] | None = None, window: Window | None = None,
           state: dict | None = None, extents: Mapping[str, Extent] | None = None) -> dict[str, Channel]:
    """The stage on its input channels, with the resources it declares for ``meta``: its outputs,
    checked against its declaration. What ``run_stage`` and ``evaluate`` share."""
    if provided is None:
        provided = _resources(stage, meta, progress)
    ctx = StageContext(channels, meta, progress, provided, window, state, extents)
    try:
        outputs = dict(stage.run(ctx, stage.params))
    except ParameterError as exc:
        raise stage_parameter(exc, stage) from None
    if warnings is not None:
        warnings.extend(w for w in ctx.warnings if w not in warnings)
    if set(outputs) != set(stage.writes):
        raise PipelineError(
            f"stage {stage.name} returned channels {sorted(outputs)} but declares {sorted(stage.writes)}")
    for topic, ch in outputs.items():
        if ch.topic != topic:
            raise PipelineError(f"stage {stage.name} returned channel {ch.topic} under topic {topic}")
    return outputs


def stage_parameter(exc: ParameterError, stage: Stage) -> PipelineError:
    """A kernel's error about its argument as the stage's about its parameter of that name
    (what ``--set`` changes); an argument the stage does not have is said as the stage's."""
    if exc.stage is not None:
        return exc
    return exc.of(stage.name) if exc.name in params_dict(stage.params) else exc.within(f"stage {stage.name}")


def _resources(stage: Stage | Sink, meta: Mapping[str, str], progress) -> dict[str, object]:
    resource_progress = (lambda what, done, total: progress(done, total)) if progress else None
    given = dict(getattr(stage, "resource_params", ()))
    return {name: stage_resources.provide(name, meta, resource_progress, given.get(name)) for name in stage.resources}


def windows(rec: Recording, stage: Stage, seconds: float | None = None) -> list[Window]:
    """Where a windowed stage's windows fall on a recording: consecutive spans of ``seconds``
    (default the stage's) of its clock channel, from the clock's first frame."""
    spec = stage.windows
    assert spec is not None
    clock = rec.info(spec.clock_topic(stage, rec.topics))
    if not clock.count or clock.start_ns is None or clock.end_ns is None:
        return [Window(0, None, 0, True, True, 0)]
    seconds = seconds or spec.seconds
    if not seconds > 0:
        raise PipelineError(f"stage {stage.name}: window length {seconds} s must be positive")
    return Window.split(clock.start_ns, clock.end_ns, seconds)


def context_ns(rec: Recording, stage: Stage) -> int:
    """The input a windowed stage is given beyond each side of a window (ns), for its
    parameters and its clock's rate (frames over their span)."""
    spec = stage.windows
    assert spec is not None
    clock = rec.info(spec.clock_topic(stage, rec.topics))
    span = (clock.end_ns - clock.start_ns) / 1e9 if clock.count > 1 and clock.start_ns is not None \
        and clock.end_ns is not None else 0.0
    rate = (clock.count - 1) / span if span > 0 else 0.0
    return int(round(spec.context_for(stage.params, rate) * 1e9))


def run_stage(rec: Recording, stage: Stage, progress: Callable[[int, int], None] | None = None,
              warnings: list[str] | None = None, window_s: float | None = None,
              decoded: Decoded | None = None) -> Recording:
    """Run one stage on a recording and append its outputs; returns the new snapshot. The
    stage's warnings (``ctx.warn``) are added to ``warnings`` when given. A windowed stage runs
    window by window (``window_s`` overrides its window length), its output streamed into the
    recording as it comes."""
    missing = [t for t in stage.reads if t not in rec]
    if missing:
        raise FileError(rec.path, f"stage {stage.name} needs channel {missing[0]}, which the recording lacks")
    inputs = input_digests(rec, stage)
    prov = Provenance(
        stage=stage.name,
        code_version=stage.code_version,
        params=stage_params(stage),
        params_digest=params_digest(stage),
        inputs=inputs,
        outputs={},
    )
    present = [t for t in stage.inputs if t in rec]
    decoded = decoded or DECODED
    extents = {t: Extent(i.count, i.start_ns, i.end_ns) for t in present for i in (rec.info(t),)}
    with stage_writer(rec, stage.name) as writer:
        if stage.windows is None:
            outputs = _apply(stage, {t: decoded.read(rec, t) for t in present}, rec.recording_metadata, progress, warnings,
                             extents=extents)
            writer.add([outputs[t] for t in stage.writes])
        else:
            provided = _resources(stage, rec.recording_metadata, progress)
            spans = windows(rec, stage, window_s)
            state: dict = {}
            context = context_ns(rec, stage)
            for w in spans:
                start = None if w.first else w.start_ns - context
                end = None if w.end_ns is None else w.end_ns + context
                channels = {t: decoded.read(rec, t, start, end) for t in present}
                step = _window_progress(progress, w.index, len(spans))
                outputs = _apply(stage, channels, rec.recording_metadata, step, warnings, provided, w, state, extents)
                writer.add([w.own(outputs[t]) for t in stage.writes])  # what it computed beyond the window is dropped
                del channels, outputs
        return writer.commit(prov)


def _window_progress(progress, index: int, count: int):
    if progress is None:
        return None
    return lambda done, total: progress(index * 1000 + (1000 * done) // max(total, 1), count * 1000)


def evaluate(channels: Mapping[str, Channel], meta: Mapping[str, str], stages: Sequence[Stage],
             progress: ProgressFactory | None = None) -> dict[str, Channel]:
    """Run the stages, in the order given, on in-memory channels: each sees the channels given
    and those the stages before it wrote, and the resources ``run_stage`` would provide for
    ``meta`` (a recording's metadata). Returns the inputs and every stage's outputs; nothing is
    written and no provenance is kept (a what-if, e.g. the stages on the simulator's true motion)."""
    known = dict(channels)
    for stage in stages:
        missing = [t for t in stage.reads if t not in known]
        if missing:
            raise PipelineError(f"stage {stage.name} needs channel {missing[0]}, which is not among its inputs")
        step = progress(stage.name) if progress else None
        known.update(_apply(stage, {t: known[t] for t in stage.inputs if t in known}, meta, step, None))
    return known


def run(recording: Path, stages: Sequence[Stage], *, force: bool = False,
        progress: ProgressFactory | None = None, window_s: float | None = None) -> list[StageResult]:
    """Bring the given (already planned, ordered) stages up to date on one recording
    (``window_s``: the windowed stages' window length instead of their own).

    All or nothing: each stage commits its channels as it finishes (so a killed run leaves the
    last committed recording, complete), but when a later stage fails the recording is put back
    as it was before the run and the error says so. A run that cannot succeed (a stage needing a
    channel that neither the recording nor an earlier stage provides) fails before any stage
    runs."""
    rec = Recording.open(recording)
    # Every chunk, not only those of the channels the stages read: a damaged file is said before
    # a stage runs on it or is reported fresh (a commit would refuse it only after the work).
    rec.verify()
    with locked(rec.path):
        pass  # the lock's holder clears what a killed writer left beside the file (its spool, its lock)
    model_input.materialise(rec)  # an attached model into the store, where the resources find it
    preflight(rec, stages)
    results: list[StageResult] = []
    decoded = DECODED
    with _before_run(rec.path) as rollback:
        for stage in stages:
            if stage.applies_when and not any(t in rec for t in stage.applies_when):
                results.append(StageResult(rec.path, stage.name, "n/a", 0.0, f"no {' or '.join(stage.applies_when)}"))
                continue
            reason = "forced" if force else staleness(rec, stage)
            if not reason:
                results.append(StageResult(rec.path, stage.name, "fresh", 0.0))
                continue
            t0 = time.perf_counter()
            warnings: list[str] = []
            rollback.before_stage()
            try:
                rec = run_stage(rec, stage, progress(stage.name) if progress else None, warnings, window_s, decoded)
            except PipelineError as exc:
                if exc.names(rec.path):
                    raise
                raise exc.within(rec.path) from None  # which recording, when many run
            rollback.committed.append(stage.name)
            results.append(StageResult(rec.path, stage.name, "ran", time.perf_counter() - t0, reason, tuple(warnings)))
    return results


def preflight(rec: Recording, stages: Sequence[Stage]) -> None:
    """Refuse a run that must fail on a missing channel, before any stage spends time or
    commits: each stage that applies needs its channels from the recording or the stages
    before it (and its own check passes on them)."""
    topics = set(rec.topics)
    for stage in stages:
        if stage.applies_when and not any(t in topics for t in stage.applies_when):
            continue
        missing = [t for t in stage.reads if t not in topics]
        if missing:
            raise FileError(rec.path, f"stage {stage.name} needs channel {missing[0]}, which the recording lacks "
                                      "and no stage of this run writes")
        if stage.check is not None:
            try:
                stage.check(topics, stage.params)
            except PipelineError as exc:
                raise exc.within(rec.path) from None
        topics |= set(stage.writes)


class _Rollback:
    """The recording as it was before a run, kept (a hard link to its bytes: stage commits
    replace the file, never write into it) from just before the run's first stage, so that a run
    whose every stage is fresh neither links nor copies anything."""

    def __init__(self, path: Path):
        self.path = path
        self.keep = path.with_name(f".{path.name}.before-run")
        self.kept = False
        self.committed: list[str] = []  # the stages that committed, in order

    def before_stage(self) -> None:
        if self.kept:
            return
        try:
            os.link(self.path, self.keep)
        except OSError:  # a filesystem without hard links
            shutil.copyfile(self.path, self.keep)
        self.kept = True


@contextlib.contextmanager
def _before_run(path: Path) -> Iterator[_Rollback]:
    """Until the block ends, be able to put the recording back: when it raises after a stage
    committed, the recording kept before the first stage replaces the one the commits made."""
    rollback = _Rollback(path)
    rollback.keep.unlink(missing_ok=True)  # a killed run's; the recording itself is complete either way
    try:
        yield rollback
    except BaseException as exc:
        if rollback.committed:
            with locked(path):
                os.replace(rollback.keep, path)
            if isinstance(exc, PipelineError):
                raise exc.also(f" (the recording is as it was before this run: its commits of "
                               f"{', '.join(rollback.committed)} were undone)") from None
        raise
    finally:
        rollback.keep.unlink(missing_ok=True)


def sink_staleness(rec: Recording, sink: Sink, out: Path) -> str:
    """Why the sink's file must be written again, or "" when it is fresh (its provenance, kept
    beside it, matches; the file is there and is what that provenance says was written)."""
    if not out.exists():
        return "never written"
    prov = provenance.read_sidecar(out)
    reason = _provenance_differs(rec, sink, prov)
    if reason:
        return reason
    assert prov is not None
    if prov.outputs.get(out.name) != provenance.file_digest(out):
        return f"{out.name} altered"
    return ""


def run_sink(rec: Recording, sink: Sink, out: Path, progress: Callable[[int, int], None] | None = None,
             decoded: Decoded | None = None) -> tuple[StageResult, object]:
    """Write the sink's file for a recording and its provenance beside it; returns the result
    and the sink's own summary."""
    t0 = time.perf_counter()
    model_input.materialise(rec)
    inputs = input_digests(rec, sink)
    decoded = decoded or DECODED
    provided = _resources(sink, rec.recording_metadata, progress)
    present = tuple(t for t in sink.inputs if t in rec)
    ctx = SinkContext(lambda t, a, b: decoded.read(rec, t, a, b), rec.info, present, rec.recording_metadata,
                      rec.path, rec.metadata_digest(), provided, progress)
    summary = sink.write(ctx, sink.params, out)
    prov = Provenance(sink.name, sink.code_version, stage_params(sink), params_digest(sink), inputs,
                      {out.name: provenance.file_digest(out)})
    provenance.write_sidecar(out, prov)
    return StageResult(rec.path, sink.name, "ran", time.perf_counter() - t0, f"wrote {out.name}"), summary


def apply_overrides(stages: Iterable[Stage], settings: Sequence[str]) -> list[Stage]:
    """Apply ``--set STAGE.PARAM=VALUE`` options to the registry, and ``--set RESOURCE.PARAM=VALUE``
    to each stage that uses the resource (one setting for all of them: the maps are drawn on the
    strain stage's tables)."""
    by_stage: dict[str, dict[str, str]] = {}
    stages = list(stages)
    settable = {r for s in stages for r in s.resources if r in stage_resources.PARAMS}
    names = {s.name for s in stages} | settable
    for item in settings:
        key, sep, value = item.partition("=")
        stage_name, dot, field = key.partition(".")
        if not sep or not dot or not field:
            raise OptionError("--set", "expected STAGE.PARAM=VALUE", repr(item))
        if stage_name not in names:
            raise OptionError("--set", f"unknown stage {stage_name!r}", repr(item), param=key)
        given = by_stage.setdefault(stage_name, {})
        if field in given:
            # One of the two would go unchecked and unused: say so rather than pick one.
            raise OptionError.setting(key, f"given twice ({given[field]!r} and {value!r})", sep=" ")
        given[field] = value
    resource_params = {r: _resource_params(r, by_stage[r]) for r in settable if r in by_stage}
    stages = [s.with_overrides(by_stage.get(s.name, {})) for s in stages]
    mine = {s.name: tuple((r, resource_params[r]) for r in s.resources if r in resource_params) for s in stages}
    return [dataclasses.replace(s, resource_params=mine[s.name]) if mine[s.name] else s for s in stages]


def _resource_params(name: str, settings: Mapping[str, str]) -> Any:
    default = stage_resources.PARAMS[name]
    if not hasattr(default, "parse"):
        return override_params(default, settings, name, f"resource {name}")
    try:
        return default.parse(settings)
    except SafetyError as bad:
        # "thresholds_pct.Supraspinatus_A": the option is thresholds_pct's, the rest of the name its line's
        key, _, within = bad.name.partition(".")
        text = settings.get(key)
        if text is not None and len(text) > 60:  # a value of 200 kB is not repeated in a line
            text = text[:40] + "..."
        if within:
            raise OptionError.setting(f"{name}.{key}", f"{within}{bad.detail}", text) from None
        raise OptionError.setting(f"{name}.{key}", bad.detail.lstrip(": "), text,
                                  sep=": " if bad.detail.startswith(":") else " ") from None


def describe(stages: Sequence[Stage]) -> list[Mapping[str, object]]:
    def resource_params(s: Stage) -> dict[str, object]:
        given = {**stage_resources.PARAMS, **dict(s.resource_params)}
        return {r: params_dict(given[r]) for r in s.resources if r in given}

    def live(s: Stage) -> dict[str, object] | None:
        # Where its live step runs and the parameters live mode gives it (None: offline only).
        if s.live is None:
            return None
        return {"process": s.live.process, "every_frame": s.live.every_frame, "defaults": dict(s.live.defaults)}

    return [
        {"name": s.name, "reads": list(s.reads), "optional_reads": list(s.optional_reads),
         "resources": list(s.resources), "writes": list(s.writes), "params": params_dict(s.params), "code_version": s.code_version,
         "resource_params": resource_params(s), "live": live(s), "description": s.description}
        for s in order(stages)
    ]
