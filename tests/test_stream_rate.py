"""One rule for a robot stream's rate (pipeline.robot.rate): the median interval of its stamps,
the stack's rate when within 2 % of one, checked against a configured rate; the ingest of a bag
and live mode take a session's rate by it alike."""

import json

import numpy as np
import pytest

from pipeline.errors import PipelineError, TopicError
from pipeline.robot import rate
from pipeline.sources import ros2

from test_robot_sessions import _raw_bag, _stack_messages, _stack_schemas
from pipeline import catalogue


def test_the_rate_is_the_stacks_when_the_stamps_are_near_it():
    t = np.cumsum(np.r_[0, np.full(299, 9_950_000)])  # 100.5 Hz: a clock 0.5 % fast
    assert rate.measured(t, "/j") == pytest.approx(100.5025, rel=1e-6)
    assert rate.recognise(t, "/j") == 100.0 and rate.stack_rate(100.5) == 100.0
    assert rate.recognise(t * 2, "/j") == pytest.approx(50.2513, rel=1e-5)  # no stack rate: as measured
    assert rate.stack_rate(50.0) is None and rate.snapped(50.0) == 50.0 and rate.snapped(495.0) == 500.0
    with pytest.raises(rate.RateMismatch) as got:
        rate.check(100.5, "/lbr/joint_states", [("the session's rate_hz", 0.0), ("live.rate_hz", 200.0)])
    e = got.value
    assert isinstance(e, TopicError) and (e.topic, e.setting, e.configured_hz) == ("/lbr/joint_states", "live.rate_hz", 200.0)
    assert str(e) == ("topic /lbr/joint_states: its stamps say 100.5 Hz, but live.rate_hz is 200 Hz (differ by 50%; "
                      "set it to 0 to take the stamps' rate)")
    with pytest.raises(TopicError, match="too few to tell the rate"):
        rate.recognise(t[:2], "/j")


def test_the_ingest_takes_a_sessions_rate_by_the_same_rule_as_live_mode(tmp_path):
    from pipeline.robot import rate as live_rate  # live mode's rule (pipeline.live.sources) is this one

    period_ns = 9_950_000
    messages = _stack_messages(120, rate_hz=1e9 / period_ns)
    bag = _raw_bag(tmp_path / "fast-clock.mcap", _stack_schemas(), messages)
    channels, meta, _ = ros2.read_session(bag)
    record = meta["recording"]
    joints = next(c for c in channels if c.topic == catalogue.JOINT_POSITION.topic)
    stamps = joints.log_time_ns
    assert record["rate_hz"] == "100" and joints.attrs["sample_rate_hz"] == "100"
    assert live_rate.recognise(stamps[:live_rate.FIRST_SAMPLES], "/lbr/joint_states") == 100.0
    assert json.loads(record["stack_conventions"])["fri_send_period_ms"] == 10.0
    assert json.loads(record["topic_report"])["/lbr/joint_states"]["rate_hz"] == pytest.approx(100.503, abs=1e-3)
    from pipeline.robot.session import Session

    with pytest.raises(PipelineError, match=r"fast-clock.mcap: topic /lbr/joint_states: its stamps say 100.5 Hz, "
                                            r"but the session's rate_hz is 200 Hz"):
        ros2.read_session(bag, Session(rate_hz=200.0))
