"""The fuzz run of tests/fuzzing.py in the suite: seeded damage of every kind of input, each
case an exit code 2 with one line naming the input, no traceback, nothing touched."""

import pytest

import fuzzing
from pipeline import catalogue

# make test draws a quick run; make regression a longer one on another seed, so that CI sees
# 720 cases a run (make test holds the 10-minute aim with the first alone).
CASES, SEED = 120, 2026
LONG_CASES, LONG_SEED = 600, 2027


def _clean(report: fuzzing.Report, cases: int) -> None:
    print(f"{len(report.outcomes)} cases: {report.counts()} by family {report.families()}")
    assert len(report.outcomes) == cases
    failures = [f"{o.verdict}: {o.case.kind}: pipeline {' '.join(o.case.argv)}: {o.err[:200]}"
                for o in report.failures()]
    assert not failures, "\n".join(failures)


@pytest.mark.slow
def test_hostile_input_gets_one_clean_line_and_touches_nothing(tmp_path):
    _clean(fuzzing.fuzz(CASES, SEED, tmp_path, workers=2), CASES)


@pytest.mark.regression
def test_a_longer_hostile_run_gets_one_clean_line_and_touches_nothing(tmp_path):
    _clean(fuzzing.fuzz(LONG_CASES, LONG_SEED, tmp_path, workers=2), LONG_CASES)


def test_the_fuzz_judge_tells_a_clean_error_from_each_failure(tmp_path):
    case = fuzzing.Case("trc/x", ("ingest",), ("ABD01.trc",), str(tmp_path))
    same = {"a": "1"}
    judge = lambda code, err, after=same, out="": fuzzing.verdict(case, code, out, err, same, after)  # noqa: E731
    assert judge(2, "error: /d/markers/ABD01.trc:7: 'abc' is not a number\n") == fuzzing.CLEAN
    assert judge(2, "error: channel /markers: frame 5 violates its schema\n") == "unnamed"
    assert judge(2, "RuntimeWarning: overflow\nerror: ABD01.trc:7: bad\n") == "noise"
    assert judge(1, "internal error: ValueError: x (set PIPELINE_DEBUG=1 for the traceback)\n") == "internal error"
    assert judge(0, "") == "accepted"
    assert judge(None, "") == "hang"
    assert judge(2, "error: ABD01.trc:7: bad\n", {"a": "2"}) == "touched"
    assert judge(1, "Traceback (most recent call last):\n  File ...\n") == "traceback"


def test_text_damage_is_wrong_beyond_doubt(tmp_path):
    """Each kind of text damage makes the reader refuse the file (the fuzz cases' premise)."""
    import random

    from pipeline.errors import PipelineError
    from pipeline.sources.formats import read_exp, read_mot, read_trc
    from pipeline.sources.seth2019 import EMG_COLUMNS, EMG_RATE_HZ

    bases = fuzzing.build_bases(tmp_path / "bases")
    readers = {"markers": ("trc", read_trc), "emg": ("exp", lambda p: read_exp(p, list(EMG_COLUMNS), EMG_RATE_HZ)),
               "ik": ("mot", read_mot)}
    rng = random.Random(3)
    for key, (fmt, read) in readers.items():
        damage = fuzzing.TextDamage(fmt, (bases.dataset / bases.files[key]).read_text().splitlines())
        read(bases.dataset / bases.files[key])  # the undamaged short file reads
        for kind in damage.kinds():
            if kind in ("folder", "fifo"):
                continue
            f = tmp_path / f"{kind}.{fmt}"
            for _ in range(3):
                f.write_bytes(damage.make(kind, rng))
                with pytest.raises(PipelineError, match=f.name):
                    read(f)


def test_python_only_numbers_are_the_same_number_to_python(tmp_path):
    """The premise of the 1_0 / Arabic-Indic / full-width damage: only the form is wrong."""
    import random

    rng = random.Random(1)
    for text in ("100", "-0.0123", "1000.000", "9", "-8.669"):
        for _ in range(10):
            form = fuzzing.python_number(text, rng)
            assert form != text and float(form) == float(text)
            assert not form.isascii() or "_" in form


def test_crafted_recordings_are_valid_mcap_but_for_what_was_crafted(tmp_path):
    """An unchanged rewrite of a recording is taken as a recording (so a refusal of a crafted one
    is for its crafted metadata), and a flipped metadata byte leaves text that is not JSON."""
    import json
    import random

    from pipeline.cli import main

    bases = fuzzing.build_bases(tmp_path / "bases")
    rec = bases.recordings[0]
    same = tmp_path / rec.name
    same.write_bytes(fuzzing.rewrite_recording(rec.read_bytes()))
    assert main(["info", str(same)]) == 0
    assert fuzzing._metadata(same, "recording") == fuzzing._metadata(rec, "recording")
    rng = random.Random(2)
    for src, key in ((rec, "ik_marker_weights"), (bases.recordings[1], "session")):
        flipped = tmp_path / f"flipped-{src.name}"
        for _ in range(5):
            flipped.write_bytes(fuzzing._metadata_value_byte(src.read_bytes(), key, rng))
            with pytest.raises(ValueError):
                json.loads(fuzzing._metadata(flipped, "recording")[key])
    for kind in fuzzing.CRAFTED_KINDS:  # every kind is made, and names a command
        src, content, commands = fuzzing.craft_recording(bases, kind, rng)
        assert content != src.read_bytes() and commands


def test_unread_damage_and_the_few_markers_base_are_what_their_cases_say(tmp_path, capsys):
    """An `unread` case's damage is in a chunk of its channel alone, in a recording that is fresh for
    the case's run (so only a check of every chunk refuses it); the `few` base has fewer markers in
    every frame than the kinematics need (so only that check names the setting)."""
    import io
    import random

    import numpy as np

    from pipeline.store import mcap_scan
    from pipeline.cli import main
    from pipeline.kernels.kinematics import Params
    from pipeline.recording import Recording

    bases = fuzzing.build_bases(tmp_path / "bases")
    rng = random.Random(5)
    for topic in fuzzing.UNREAD_TOPICS:
        damage = mcap_scan.find_damage(io.BytesIO(fuzzing.damage_chunk_of(bases.processed.read_bytes(), topic, rng)))
        assert damage is not None and damage.endswith(f"(messages of {topic})"), damage
    copy = tmp_path / bases.processed.name
    copy.write_bytes(bases.processed.read_bytes())
    capsys.readouterr()
    assert main(["run", str(copy), *fuzzing.FRESH_KINEMATICS]) == 0
    assert " fresh " in capsys.readouterr().err
    markers = Recording.open(bases.few).read(catalogue.MARKERS.topic)
    present = (~np.isnan(markers.values[:, :, 0])).sum(axis=1)
    assert present.max() == fuzzing.FEW_MARKERS < Params().min_markers
