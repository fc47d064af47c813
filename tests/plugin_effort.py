"""A stage added by a plugin, as a lab adds one without editing the pipeline
(``PIPELINE_STAGES=plugin_effort``, this folder on ``sys.path``): its kernel, its stage and its
catalogue entry, nothing else. The muscles' total effort per frame, offline and live, drawn by the
generic view as a time series (tests/test_stage_plugins.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import catalogue
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext
from pipeline.store.channel import Channel

EFFORT = catalogue.register(catalogue.ChannelSpec(
    "/effort/total", "pipeline.Scalars", ("sum", "sum_of_squares"), ("activation", "1"), "frame",
    "the muscles' total activation and the sum of its squares (the effort RMR minimises)", view="series"))


def total_effort(activations: np.ndarray) -> np.ndarray:
    """The kernel: per frame (row), the sum of the activations and of their squares; NaN where the
    frame has no solution."""
    a = np.asarray(activations, dtype=np.float64)
    return np.column_stack([a.sum(axis=1), np.square(a).sum(axis=1)])


@dataclass(frozen=True)
class Params:
    """No parameters: the effort of every muscle the activations hold."""


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    act = ctx.channels[catalogue.ACTIVATION.topic]
    attrs = {"sample_rate_hz": act.attrs.get("sample_rate_hz", "")}
    return {EFFORT.topic: EFFORT.channel(act.log_time_ns, total_effort(act.values), attrs)}


class LiveEffort(Step):
    """The same kernel, one frame at a time in live mode's frame loop (after the muscle solve)."""

    phases = ("effort",)

    def __init__(self, ctx: LiveContext, p: Params):
        self.unsolved = np.full(len(EFFORT.names or ()), np.nan)

    def __call__(self, frame: LiveFrame) -> None:
        frame.values[EFFORT.topic] = total_effort(frame.values[catalogue.ACTIVATION.topic][None, :])[0]
        frame.mark()

    def skip(self, frame: LiveFrame) -> None:
        frame.values[EFFORT.topic] = self.unsolved


def live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    return [LiveChannel(EFFORT, {"sample_rate_hz": f"{rate_hz:g}"})]


STAGE = Stage(name="effort", reads=(catalogue.ACTIVATION.topic,), writes=(EFFORT.topic,), params=Params(), run=run,
              description="the muscles' total effort per frame (a plugin's)",
              live=Live(build=LiveEffort, channels=live_channels))
