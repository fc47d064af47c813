"""One `pipeline run --stage all` builds each model once and decodes each channel once: the
runner provides models as resources and keeps what it decoded (issue 19)."""

import json

import pytest


@pytest.mark.slow
def test_a_run_builds_each_model_and_decodes_each_channel_once(processed_abd01):
    counts = json.loads((processed_abd01.path.parent / "counts.json").read_text())
    loads = {tuple(k): v for k, v in counts["loads"]}
    assert loads, "the run built no model"
    variants = {variant for variant, _ in loads}
    assert {"model", "rmr"} <= variants  # IK and the solve need their own preparations
    assert {k: v for k, v in loads.items() if v != 1} == {}
    assert len({sha for _, sha in loads}) == 1  # one model file
    decodes = counts["decodes"]
    assert "/kinematics/q" in decodes and "/rmr/activation" in decodes
    assert {t: n for t, n in decodes.items() if n != 1} == {}
