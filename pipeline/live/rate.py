"""The stream's frame rate in live mode: :mod:`pipeline.robot.rate`'s rule (the ingest's too),
on the stream's first :data:`FIRST_SAMPLES` joint_states stamps, checked against the session's
``rate_hz`` and ``--set live.rate_hz``."""

from __future__ import annotations

from pipeline.robot.rate import FIRST_SAMPLES, STACK_RATES_HZ, TOLERANCE, RateMismatch, recognise

__all__ = ["FIRST_SAMPLES", "STACK_RATES_HZ", "TOLERANCE", "RateMismatch", "recognise"]
