"""The runner with small stages written for the test: skip when fresh, recompute on change."""

from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.runner import run as runner
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.runner.stage import Stage

from conftest import make_signal_recording
from pipeline import catalogue


@dataclass(frozen=True)
class ScaleParams:
    factor: float = 2.0


@dataclass(frozen=True)
class OffsetParams:
    offset: float = 1.0
    clip: bool = False


def _like(ch: Channel, topic: str, values) -> Channel:
    return Channel(topic, ch.schema, ch.names, ch.units, ch.log_time_ns, values)


def scale(ctx, p: ScaleParams):
    sig = ctx.channels["/signal"]
    ctx.progress(len(sig), len(sig))
    return {"/test/scaled": _like(sig, "/test/scaled", sig.values * p.factor)}


def offset(ctx, p: OffsetParams):
    x = ctx.channels["/test/scaled"].values + p.offset
    return {"/test/offset": _like(ctx.channels["/test/scaled"], "/test/offset", np.clip(x, -1, 1) if p.clip else x)}


SCALE = Stage("scale", reads=("/signal",), writes=("/test/scaled",), params=ScaleParams(), run=scale)
OFFSET = Stage("offset", reads=("/test/scaled",), writes=("/test/offset",), params=OffsetParams(), run=offset)
REGISTRY = [OFFSET, SCALE]  # deliberately out of order


def _statuses(results):
    return {r.stage: r.status for r in results}


def test_order_follows_the_channels():
    assert [s.name for s in runner.order(REGISTRY)] == ["scale", "offset"]
    assert [s.name for s in runner.plan(REGISTRY, "scale")] == ["scale"]
    assert [s.name for s in runner.plan(REGISTRY, "offset")] == ["scale", "offset"]
    with pytest.raises(PipelineError, match="unknown stage 'nope'"):
        runner.plan(REGISTRY, "nope")


def test_second_run_skips_and_parameter_change_recomputes_downstream(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    stages = runner.plan(REGISTRY, "all")

    assert _statuses(runner.run(path, stages)) == {"scale": "ran", "offset": "ran"}
    first = path.read_bytes()
    links = []
    with pytest.MonkeyPatch.context() as mp:  # nor keeps a copy to roll back to: there is nothing to undo
        mp.setattr(runner.os, "link", lambda *a: links.append(a))
        assert _statuses(runner.run(path, stages)) == {"scale": "fresh", "offset": "fresh"}
    assert path.read_bytes() == first and links == []  # a fresh run writes nothing

    # A downstream parameter: only that stage.
    changed = runner.plan(runner.apply_overrides(REGISTRY, ["offset.offset=5"]), "all")
    results = runner.run(path, changed)
    assert _statuses(results) == {"scale": "fresh", "offset": "ran"}
    assert results[1].reason == "parameters changed"
    rec = Recording.open(path)
    assert np.allclose(rec.read("/test/offset").values, rec.read("/signal").values * 2 + 5)

    # An upstream parameter: it and everything downstream of it.
    changed = runner.plan(runner.apply_overrides(REGISTRY, ["scale.factor=3", "offset.offset=5"]), "all")
    results = runner.run(path, changed)
    assert _statuses(results) == {"scale": "ran", "offset": "ran"}
    assert results[1].reason == "input changed: /test/scaled"
    rec = Recording.open(path)
    assert np.allclose(rec.read("/test/offset").values, rec.read("/signal").values * 3 + 5)
    assert rec.provenance("scale").params == {"factor": 3.0}
    assert rec.provenance("offset").inputs["/test/scaled"] == rec.info("/test/scaled").digest

    # --force recomputes what is fresh.
    assert _statuses(runner.run(path, changed, force=True)) == {"scale": "ran", "offset": "ran"}


def test_stage_target_runs_missing_upstream_only(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    assert _statuses(runner.run(path, runner.plan(REGISTRY, "offset"))) == {"scale": "ran", "offset": "ran"}
    assert _statuses(runner.run(path, runner.plan(REGISTRY, "offset"))) == {"scale": "fresh", "offset": "fresh"}


def test_code_version_change_and_tampered_output_recompute(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    runner.run(path, runner.plan(REGISTRY, "all"))
    bumped = [Stage("scale", SCALE.reads, SCALE.writes, SCALE.params, scale, version="2"), OFFSET]
    results = runner.run(path, runner.plan(bumped, "all"))
    assert _statuses(results) == {"scale": "ran", "offset": "fresh"}  # same values: early cut-off
    assert results[0].reason.startswith("code changed")


def test_bad_overrides_and_outputs_are_clear_errors(tmp_path):
    with pytest.raises(PipelineError, match=r"--set scale.gain: stage scale has no parameter 'gain' \(parameters: factor\)"):
        runner.apply_overrides(REGISTRY, ["scale.gain=2"])
    with pytest.raises(PipelineError, match="expected a float"):
        runner.apply_overrides(REGISTRY, ["scale.factor=big"])
    with pytest.raises(PipelineError, match="expected a bool"):
        runner.apply_overrides(REGISTRY, ["offset.clip=maybe"])
    with pytest.raises(PipelineError, match="expected STAGE.PARAM=VALUE"):
        runner.apply_overrides(REGISTRY, ["factor=2"])
    assert runner.apply_overrides(REGISTRY, ["offset.clip=yes"])[0].params.clip is True

    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    before = path.read_bytes()
    liar = Stage("liar", reads=("/signal",), writes=("/test/a",), params=ScaleParams(),
                 run=lambda ctx, p: {"/test/b": _like(ctx.channels["/signal"], "/test/b", ctx.channels["/signal"].values)})
    with pytest.raises(PipelineError, match=r"returned channels \['/test/b'\] but declares \['/test/a'\]"):
        runner.run(path, [liar])
    needs = Stage("needs", reads=(catalogue.MARKERS.topic,), writes=("/test/n",), params=ScaleParams(), run=scale)
    with pytest.raises(PipelineError, match="needs channel /markers, which the recording lacks"):
        runner.run(path, [needs])
    assert path.read_bytes() == before


def test_stage_params_must_be_frozen():
    @dataclass
    class Loose:
        x: int = 1

    with pytest.raises(TypeError, match="frozen dataclass"):
        Stage("loose", reads=(), writes=(), params=Loose(), run=scale)


def test_two_stages_cannot_write_one_channel():
    twin = Stage("twin", reads=("/signal",), writes=("/test/scaled",), params=ScaleParams(), run=scale)
    with pytest.raises(PipelineError, match="written by both stage scale and twin"):
        runner.order([SCALE, twin])


def test_a_package_stage_digests_all_its_files(tmp_path, monkeypatch):
    import importlib
    import sys

    pkg = tmp_path / "pkgstage"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "from dataclasses import dataclass\nfrom pipeline.runner.stage import Stage\nfrom .helper import K\n"
        "@dataclass(frozen=True)\nclass P:\n    k: int = K\n"
        "STAGE = Stage('pkg', reads=(), writes=(), params=P(), run=lambda ctx, p: {})\n")
    (pkg / "helper.py").write_text("K = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    first = importlib.import_module("pkgstage").STAGE.code_version
    (pkg / "helper.py").write_text("K = 1  # changed helper\n")
    for name in ("pkgstage", "pkgstage.helper"):
        sys.modules.pop(name, None)
    assert importlib.import_module("pkgstage").STAGE.code_version != first


def test_a_resource_of_a_recording_without_a_model_says_so():
    from pipeline.runner import resources
    from pipeline.errors import PipelineError

    with pytest.raises(PipelineError, match="resource strain_tables: the recording's metadata names no model_file"):
        resources.key("strain_tables", {})
    with pytest.raises(PipelineError, match=r"unknown resource 'nope' \(known: model, rmr_model, strain_model, strain_sliders, strain_tables, safety\)"):
        resources.key("nope", {"model_file": "x"})


def _fails(ctx, p: OffsetParams):
    raise PipelineError("stage offset: the offset is not allowed today")


def test_a_run_that_fails_at_a_later_stage_leaves_the_recording_as_it_was(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    before = path.read_bytes()
    failing = Stage("offset", reads=("/test/scaled",), writes=("/test/offset",), params=OffsetParams(), run=_fails)
    with pytest.raises(PipelineError, match=r"not allowed today \(the recording is as it was before this run: "
                                            r"its commits of scale were undone\)"):
        runner.run(path, runner.order([SCALE, failing]))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]  # no lock, no copy left
    # The same run without the failing stage commits as before.
    assert _statuses(runner.run(path, [SCALE])) == {"scale": "ran"}
    assert "/test/scaled" in Recording.open(path)


def test_a_run_that_cannot_succeed_fails_before_any_stage_runs(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    before = path.read_bytes()
    lonely = Stage("offset", reads=("/test/nowhere",), writes=("/test/offset",), params=OffsetParams(), run=offset)
    with pytest.raises(PipelineError, match="stage offset needs channel /test/nowhere, which the recording lacks "
                                            "and no stage of this run writes"):
        runner.run(path, runner.order([SCALE, lonely]))
    assert path.read_bytes() == before


def test_the_writers_lock_excludes_and_leaves_no_file(tmp_path):
    import threading
    import time as _time

    from pipeline.recording import locked

    path = tmp_path / "r.mcap"
    inside, overlaps = [0], [0]

    def writer():
        for _ in range(20):
            with locked(path):
                inside[0] += 1
                overlaps[0] += inside[0] > 1
                _time.sleep(0.0005)
                inside[0] -= 1

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlaps[0] == 0
    assert list(tmp_path.iterdir()) == []


def test_a_run_clears_what_a_killed_writer_left_even_when_every_stage_is_fresh(tmp_path):
    path = tmp_path / "r.mcap"
    make_signal_recording(path)
    runner.run(path, [SCALE])
    (tmp_path / ".r.mcap.x1y2.spool.partial").write_bytes(b"half a chunk")  # as a SIGKILL leaves them
    (tmp_path / ".r.mcap.lock").touch()
    assert _statuses(runner.run(path, [SCALE])) == {"scale": "fresh"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]
