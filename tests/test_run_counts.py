"""One `pipeline run --stage all` builds each model once and decodes each channel once: the
runner provides models as resources and keeps what it decoded (issue 19)."""

import json

import pytest
from pipeline import catalogue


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
    assert catalogue.Q.topic in decodes and catalogue.ACTIVATION.topic in decodes
    assert {t: n for t, n in decodes.items() if n != 1} == {}


@pytest.mark.slow
def test_the_decode_cache_sizes_a_channel_as_its_decoded_values(processed_abd01):
    from pipeline.runner.decoded import estimate_bytes

    rec = processed_abd01
    for topic in (catalogue.MARKERS.topic, catalogue.Q.topic, catalogue.MAP_STRAIN.topic, catalogue.MAP_UNSAFE.topic):
        ch = rec.read(topic)
        decoded = ch.values.nbytes + ch.log_time_ns.nbytes
        assert 0.9 * decoded <= estimate_bytes(rec.info(topic)) <= 1.1 * decoded, topic
