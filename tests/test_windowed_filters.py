"""The kinematics' and the forces' filters in windows: the zero-phase filter fed window by window
is the whole-session filter (sosfiltfilt with the same end extensions) within 1e-9, for windows
far shorter than its reach, and gives the same bits wherever the windows fall; the causal and
Kalman estimators, carried from window to window, are the whole-session run bit for bit."""

import shutil

import numpy as np
import pytest

from pipeline.runner import run as runner
from pipeline.kernels.dsp import filtfilt_matlab
from pipeline.errors import PipelineError
from pipeline.kernels import forces as forces_kernel
from pipeline.kernels.filters import butter_sos
from pipeline.kernels.streams import SeriesFilter
from pipeline.kernels.zero_phase import TOLERANCE, Reach
from pipeline.recording import Recording

from conftest import simulated_session
from pipeline import catalogue

FILTERED = (catalogue.Q.topic, catalogue.QD.topic, catalogue.QDD.topic)
WRENCH = catalogue.ELBOW_WRENCH.topic


def _feed(filt: SeriesFilter, x: np.ndarray, t: np.ndarray, sizes) -> list[np.ndarray]:
    """``filt`` over ``x`` in windows of the given sizes, as a stage feeds it: the frames its
    outputs need, then the outputs of the window's frames."""
    n, a, out = len(x), 0, []
    for size in sizes:
        b = min(n, a + size)
        need = filt.needs(b)
        if need > filt.fed:
            filt.feed(x[filt.fed:need], t[filt.fed:need])
        out.append(filt.take(a, b))
        a = b
        if a == n:
            break
    assert a == n
    return [np.concatenate(parts) for parts in zip(*out)]


def _signal(n: int, rate: float, seed: int, jitter: float = 0.0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate + rng.uniform(0, jitter / rate, n)
    x = np.column_stack([np.sin(2 * np.pi * 0.3 * t), np.cumsum(rng.normal(size=n)) * 0.02, 0.5 * np.ones(n)])
    return t, x + rng.normal(scale=0.01, size=x.shape)


@pytest.mark.parametrize("rate, n, jitter", [(100.0, 1091, 0.0), (100.0, 5000, 0.0), (200.0, 9001, 0.3)])
def test_the_zero_phase_filter_in_windows_is_filtfilt_and_its_central_differences(rate, n, jitter):
    t, x = _signal(n, rate, seed=int(n), jitter=jitter)
    sos = butter_sos(4, 3.0, rate)
    q = filtfilt_matlab(sos, x, axis=0)
    qd = np.gradient(q, t, axis=0, edge_order=1)
    qdd = np.gradient(qd, t, axis=0, edge_order=1)
    block = Reach(sos).block(rate, 2)
    rng = np.random.default_rng(7)
    results = []
    for sizes in ([n], [37] * n, list(rng.integers(1, 300, size=n))):  # 37 frames: a twentieth of the reach
        filt = SeriesFilter("zero_phase", n, rate, 2, sos)
        results.append(_feed(filt, x, t, sizes))
        filt.check("test")
    for got in results[1:]:  # wherever the windows fall, the same bits
        assert all(np.array_equal(a, b) for a, b in zip(got, results[0]))
    if n <= 2 * block:  # every block's backward pass starts at the session's end: filtfilt's own
        assert all(np.array_equal(a, b) for a, b in zip(results[0], (q, qd, qdd)))
    for got, want in zip(results[0], (q, qd, qdd)):
        assert np.max(np.abs(got - want)) < TOLERANCE


def test_the_zero_phase_bound_is_the_filters_and_refuses_data_it_is_not_sized_for():
    rate, n = 100.0, 4000
    sos = butter_sos(4, 3.0, rate)
    block = Reach(sos).block(rate, 2)
    assert 5.0 < block / rate < 10.0  # the 3 Hz filter's state error decays under 1e-9 in a few seconds
    t, x = _signal(n, rate, seed=3)
    filt = SeriesFilter("zero_phase", n, rate, 0, sos)
    got = _feed(filt, x, t, [n])[0]
    assert filt.zero_phase is not None and filt.reach is not None
    bound = filt.zero_phase.bound(filt.reach, 0)
    assert 0 < bound < TOLERANCE / 1e3
    # The blocks' truncation within its bound; what is left is rounding (two orders of summation).
    assert np.max(np.abs(got - filtfilt_matlab(sos, x, axis=0))) < bound + 1e-12
    huge = SeriesFilter("zero_phase", n, rate, 2, sos)
    _feed(huge, x * 1e12, t, [500] * 8)
    with pytest.raises(PipelineError, match="channel /test: the windowed zero-phase filter's error bound"):
        huge.check("channel /test")


def test_the_forces_line_extended_filter_in_windows_is_the_whole_sessions():
    rate, n = 100.0, 6000
    t, x = _signal(n, rate, seed=11)
    p = forces_kernel.Params()
    want = forces_kernel.zero_phase_lowpass(x, t, butter_sos(p.filter_order, p.cutoff_hz, rate), rate, p.cutoff_hz)
    from pipeline.robot.session import Session

    whole, _ = forces_kernel.series_filter(p, Session(), n, rate)
    windowed, _ = forces_kernel.series_filter(p, Session(), n, rate)
    a = _feed(whole, x, t, [n])[0]
    b = _feed(windowed, x, t, [70] * n)[0]
    assert np.array_equal(a, b)
    assert np.max(np.abs(a - want)) < TOLERANCE


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 40 s simulated session (4001 frames at 100 Hz): several of the filter's blocks."""
    folder = tmp_path_factory.mktemp("windowed-filters")
    _, rec = simulated_session(folder, 40.0)
    return rec


def _run(path, tmp_path, name, stage_name, window_s, **overrides):
    import stages

    copy = tmp_path / f"{name}.mcap"
    if not copy.exists():
        shutil.copy(path, copy)
    stage = next(s for s in stages.registry() if s.name == stage_name)
    stage = stage.with_overrides({k: str(v) for k, v in overrides.items()})
    return runner.run_stage(Recording.open(copy), stage, window_s=window_s)


def test_kinematics_and_forces_in_windows_are_the_whole_session_filter_within_1e9(session, tmp_path):
    whole = _run(session, tmp_path, "whole", "kinematics", 1000.0)
    whole = _run(session, tmp_path, "whole", "forces", 1000.0)
    windowed = _run(session, tmp_path, "windowed", "kinematics", 0.7)
    windowed = _run(session, tmp_path, "windowed", "forces", 0.7)
    raw = _run(session, tmp_path, "raw", "forces", 1000.0, cutoff_hz=0.0)  # the wrench before its filter

    q_raw = whole.read(catalogue.Q_UNFILTERED.topic)
    n, t = len(q_raw), q_raw.time
    rate = 1.0 / float(np.median(np.diff(t)))  # the whole session's, as the stage once took it
    sos = butter_sos(4, 3.0, rate)
    block = Reach(sos).block(rate, 2)
    assert 0.7 * rate < block / 5 and n > 4 * block  # windows far inside the reach, blocks started inside the session
    q = filtfilt_matlab(sos, q_raw.values, axis=0)
    qd = np.gradient(q, t, axis=0, edge_order=1)
    qdd = np.gradient(qd, t, axis=0, edge_order=1)
    for topic, want in zip(FILTERED, (q, qd, qdd)):
        a, b = whole.read(topic), windowed.read(topic)
        assert np.array_equal(a.values, b.values) and dict(a.attrs) == dict(b.attrs), topic
        assert np.max(np.abs(b.values - want)) < TOLERANCE, topic
    unfiltered = raw.read(WRENCH)
    want = forces_kernel.zero_phase_lowpass(unfiltered.values, unfiltered.time, sos, rate, 3.0)
    a, b = whole.read(WRENCH), windowed.read(WRENCH)
    assert np.array_equal(a.values, b.values) and dict(a.attrs) == dict(b.attrs)
    assert np.max(np.abs(b.values - want)) < TOLERANCE
    # What the test tells apart: each 0.7 s window filtered with 1 s either side is off by far more.
    context = int(rate)
    naive = np.concatenate([filtfilt_matlab(sos, q_raw.values[max(0, a - context):a + 70 + context], axis=0)
                            [a - max(0, a - context):][:70] for a in range(0, n, 70)])
    assert np.max(np.abs(naive - q)) > 100 * TOLERANCE


@pytest.mark.parametrize("method", ["causal", "kalman"])
def test_causal_and_kalman_estimators_in_windows_are_the_whole_run_bit_for_bit(session, tmp_path, method):
    for name, window_s in (("whole", 1000.0), ("windowed", 0.7)):
        _run(session, tmp_path, name, "kinematics", window_s, method=method)
        _run(session, tmp_path, name, "forces", window_s, method=method)
    a, b = Recording.open(tmp_path / "whole.mcap"), Recording.open(tmp_path / "windowed.mcap")
    for topic in (*FILTERED, WRENCH):
        x, y = a.read(topic), b.read(topic)
        assert np.array_equal(x.values, y.values) and dict(x.attrs) == dict(y.attrs), topic
        assert a.info(topic).digest == b.info(topic).digest
    assert a.read(catalogue.Q.topic).attrs["filter"] == method
