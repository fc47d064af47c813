"""The typed errors: each prints the one line users have always seen, carries what it is about
as attributes, keeps its type when a caller adds context, and pickles whole (Dask, helpers)."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest

from pipeline import errors
from pipeline.errors import (ChannelError, FileError, ModelMismatch, OptionError, ParameterError, PipelineError,
                             SettingError, TopicError)
from pipeline import catalogue

ROOT = Path(__file__).resolve().parent.parent


def test_each_kind_prints_its_line_and_keeps_its_parts():
    e = FileError("x.trc", "'abc' is not a number", line=3)
    assert str(e) == "x.trc:3: 'abc' is not a number" and e.path == Path("x.trc") and e.line == 3
    assert str(FileError("./a b.mcap", "no such recording")) == "./a b.mcap: no such recording"
    o = OptionError("--workers", "must be at least 1", 0)
    assert str(o) == "option --workers 0: must be at least 1" and o.option == "--workers" and o.value == 0
    s = OptionError.setting("kinematics.cutoff_hz", "expected a float (a number)", "abc")
    assert str(s) == "option --set kinematics.cutoff_hz=abc: expected a float (a number)"
    assert s.param == "kinematics.cutoff_hz"
    assert str(ChannelError(catalogue.MARKERS.topic, "times are not in increasing order")) == \
        "channel /markers: times are not in increasing order"
    assert str(TopicError("/lbr/joint_states", "has 1 messages")) == "topic /lbr/joint_states: has 1 messages"
    assert str(SettingError("max_gap_s", " must be positive", "s.toml")) == "s.toml: session setting 'max_gap_s' must be positive"
    assert all(issubclass(k, PipelineError) for k in (FileError, OptionError, ParameterError, ChannelError,
                                                      SettingError, ModelMismatch))
    assert str(PipelineError("two\n  lines")) == "two lines"


def test_a_kernels_argument_is_named_as_its_callers_parameter():
    e = ParameterError("cutoff_hz", "must lie in (0, 50) Hz for 100 Hz data", 80.0)
    assert str(e) == "cutoff_hz=80.0 must lie in (0, 50) Hz for 100 Hz data" and e.option is None
    forces = e.of("forces")
    assert str(forces) == "stage forces: cutoff_hz=80.0 must lie in (0, 50) Hz for 100 Hz data (--set forces.cutoff_hz)"
    assert forces.option == "forces.cutoff_hz" and e.stage is None  # the kernel's own is left as it was
    assert forces.of("kinematics") is forces  # claimed once, by the caller nearest the kernel
    assert str(ParameterError("order", "must be at least 1", 0).of("forces", "filter_order")) == \
        "stage forces: order=0 must be at least 1 (--set forces.filter_order)"


def test_context_keeps_the_type_and_says_which_file():
    e = FileError("/r/a.mcap", "no channel '/q'")
    assert e.names("/r/a.mcap") and not e.names("/r/b.mcap")
    c = ChannelError("/q", "has no value named 'x'").within(Path("/r/a.mcap"))
    assert isinstance(c, ChannelError) and c.topic == "/q" and c.names(Path("/r/a.mcap"))
    assert str(c) == "/r/a.mcap: channel /q: has no value named 'x'"
    undone = c.also(" (the recording is as it was before this run)")
    assert str(undone) == "/r/a.mcap: channel /q: has no value named 'x' (the recording is as it was before this run)"
    work = Path("/r/.a.mcap.finish.partial")
    moved = FileError(work.with_name(work.name + ".x1.partial"), "not an MCAP file").relocated(
        Path("/r/a.mcap"), lambda p: work.name in p.name)
    assert str(moved) == "/r/a.mcap: not an MCAP file" and moved.path == Path("/r/a.mcap")
    inner = ChannelError("/q", "bad").within(work).relocated(Path("/r/a.mcap"), lambda p: p == work)
    assert str(inner) == "/r/a.mcap: channel /q: bad"


@pytest.mark.parametrize("exc", [
    FileError("x.trc", "bad", line=3),
    OptionError.setting("maps.cadence_hz", "is above the maximum 1000", "2000"),
    ParameterError("cutoff_hz", "must lie in (0, 50) Hz", 80.0).of("forces"),
    ParameterError("threshold_pct", "has 3 values, expected 8"),
    ChannelError("/q", "bad").within("r.mcap").also(" (undone)"),
    SettingError("model", ": no such file", "s.toml"),
    PipelineError("plain"),
])
def test_errors_pickle_whole(exc):
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is type(exc) and str(back) == str(exc) and back.__dict__ == exc.__dict__


def _inspected_text(tree: ast.AST) -> list[int]:
    """Lines where a handler of a project error reads the error's text: ``str(exc)`` taken
    apart (a method called on it, ``in`` it, a regular expression on it), or ``exc.args``."""
    caught = {"PipelineError", *(n for n in dir(errors) if isinstance(getattr(errors, n), type)
                                 and issubclass(getattr(errors, n), PipelineError)),
              "WorkerError", "DecodeError", "BraceMismatch"}
    found = []
    for handler in ast.walk(tree):
        if not (isinstance(handler, ast.ExceptHandler) and handler.name):
            continue
        types = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
        if not any(isinstance(t, (ast.Name, ast.Attribute)) and getattr(t, "id", getattr(t, "attr", "")) in caught
                   for t in types):
            continue
        name = handler.name

        def is_text(node: ast.AST) -> bool:
            return isinstance(node, ast.Call) and getattr(node.func, "id", "") == "str" and len(node.args) == 1 \
                and isinstance(node.args[0], ast.Name) and node.args[0].id == name

        for node in ast.walk(ast.Module(body=handler.body, type_ignores=[])):
            if isinstance(node, ast.Attribute) and node.attr == "args" and getattr(node.value, "id", "") == name:
                found.append(node.lineno)
            elif isinstance(node, ast.Attribute) and is_text(node.value):
                found.append(node.lineno)
            elif isinstance(node, ast.Compare) and any(isinstance(op, (ast.In, ast.NotIn)) for op in node.ops) \
                    and any(is_text(c) for c in node.comparators):
                found.append(node.lineno)
            elif isinstance(node, ast.Call) and getattr(node.func, "value", None) is not None \
                    and getattr(node.func.value, "id", "") == "re" and any(is_text(a) for a in node.args):
                found.append(node.lineno)
    return found


def test_no_code_decides_by_an_errors_text():
    found = []
    for package in ("pipeline", "stages"):
        for path in sorted((ROOT / package).rglob("*.py")):
            found += [f"{path.relative_to(ROOT)}:{n}" for n in _inspected_text(ast.parse(path.read_text()))]
    assert not found, "an error's text is inspected (decide by its type and attributes):\n" + "\n".join(found)


def test_a_failed_cluster_task_is_said_as_the_recording_the_user_named(tmp_path, monkeypatch):
    from pipeline.cli.run import _task_error
    from pipeline.reports.study.execute import Outcome

    monkeypatch.chdir(tmp_path)
    given = Path("a.mcap")
    worker_side = FileError(given.resolve(), "stage rmr needs channel /kinematics/q, which the recording lacks")
    said = _task_error(given, Outcome("run-0-a", error=f"FileError: {worker_side}", exception=worker_side))
    assert str(said) == "a.mcap: stage rmr needs channel /kinematics/q, which the recording lacks"
    assert isinstance(said, FileError) and said.path == given
    other = _task_error(given, Outcome("run-0-a", error="ChannelError: channel /q: bad",
                                       exception=ChannelError("/q", "bad")))
    assert str(other) == "a.mcap: channel /q: bad" and isinstance(other, ChannelError)
    bug = _task_error(given, Outcome("run-0-a", error="KeyError: 'x'", exception=KeyError("x")))
    assert str(bug) == "a.mcap: KeyError: 'x'" and type(bug) is PipelineError
