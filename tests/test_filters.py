"""The Butterworth design the kinematics and the forces share refuses a cutoff at or above the
data's Nyquist rate, naming its own argument; the stage that called it says which of its
parameters that is."""

from dataclasses import dataclass

import pytest

from pipeline.runner import run as runner
from pipeline.errors import ParameterError, PipelineError
from pipeline.kernels.filters import butter_sos
from pipeline.runner.stage import Stage


def test_cutoff_at_nyquist_of_a_measured_rate_is_refused():
    # 1 / median(dt) of 100 Hz stamps is 100.00000000000213, whose half is above 50 by a hair.
    with pytest.raises(ParameterError, match=r"^cutoff_hz=50.0 must lie in \(0, 50\) Hz for 100 Hz data$") as got:
        butter_sos(4, 50.0, 100.00000000000213)
    assert got.value.name == "cutoff_hz" and got.value.value == 50.0 and got.value.stage is None
    assert butter_sos(4, 49.9, 100.00000000000213).shape == (2, 6)


@dataclass(frozen=True)
class _Params:
    cutoff_hz: float = 80.0


def _filtering(ctx, p):
    butter_sos(4, p.cutoff_hz, 100.0)
    return {}


def test_the_kernels_error_names_the_calling_stages_parameter():
    from stages import forces, kinematics

    exc = pytest.raises(ParameterError, butter_sos, 4, 80.0, 100.0).value
    assert str(runner.stage_parameter(exc, forces.STAGE)) == \
        "stage forces: cutoff_hz=80.0 must lie in (0, 50) Hz for 100 Hz data (--set forces.cutoff_hz)"
    assert str(runner.stage_parameter(exc, kinematics.STAGE)) == \
        "stage kinematics: cutoff_hz=80.0 must lie in (0, 50) Hz for 100 Hz data (--set kinematics.cutoff_hz)"
    # The runner says it for any stage it runs.
    stage = Stage(name="smoothing", reads=(), writes=(), params=_Params(), run=_filtering)
    with pytest.raises(PipelineError, match=r"^stage smoothing: cutoff_hz=80.0 .*\(--set smoothing.cutoff_hz\)$"):
        runner.evaluate({}, {}, [stage])
