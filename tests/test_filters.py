"""The kinematics stage's Butterworth design refuses a cutoff at or above the data's Nyquist rate."""

import pytest

from pipeline.errors import PipelineError
from pipeline.kernels.filters import butter_sos


def test_cutoff_at_nyquist_of_a_measured_rate_is_refused():
    # 1 / median(dt) of 100 Hz stamps is 100.00000000000213, whose half is above 50 by a hair.
    with pytest.raises(PipelineError, match=r"cutoff_hz=50.0 must lie in \(0, 50\) Hz .*--set kinematics.cutoff_hz"):
        butter_sos(4, 50.0, 100.00000000000213)
    assert butter_sos(4, 49.9, 100.00000000000213).shape == (2, 6)
