"""The channels of a live recording: the robot's raw topics as they arrived, and live mode's
results under ``/live/`` with the same names, schemas and units as the offline stages' channels.

Every channel's identity (topic, schema, names, units, description) is the catalogue's
(:mod:`pipeline.catalogue`: :data:`~pipeline.catalogue.ROBOT_RAW`, each live step's outputs as ``spec.live``, :data:`~pipeline.catalogue.LIVE_FRAMES`,
:data:`~pipeline.catalogue.DECODE_ERRORS`); what a session adds to it (the names the model gives,
the stream's rate, the filter, the grid's axes) each stage's live step says
(:attr:`pipeline.runner.live_step.Live.channels`).

Live mode records the results a therapist acts on (filtered pose, elbow wrench, activations and
reserves, GH force, solver status, tendon strain, maps) and how each frame was handled; the
intermediate channels (q before filtering, qd, qdd, residuals, l_MT, passive strain) are left to
the offline run, which recomputes them exactly (the recording's encoding is most of the
recorder's work, and it shares the machine with the frame loop).

Live results keep their own prefix so that ``pipeline run`` on a live recording writes the offline
reference beside them rather than over them: the recording then holds both what the therapist
saw and what the offline pipeline makes of the same raw data (``pipeline validate live``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from pipeline import catalogue
from pipeline.catalogue import ChannelSpec
from pipeline.kernels.lbr import JOINTS
from pipeline.runner.live_step import LiveChannel


@dataclass(frozen=True)
class Spec:
    """A channel's identity, fixed before its first message (an MCAP channel record): a
    catalogue spec with the names and units it leaves open filled in, and its attributes."""

    topic: str
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    attrs: Mapping[str, str] = field(default_factory=dict)
    raw: bool = False
    grid_shape: tuple[int, int] | None = None  # a grid channel's (plane_elv, shoulder_elv) nodes

    @classmethod
    def of(cls, spec: ChannelSpec, attrs: Mapping[str, str], names: Sequence[str] | None = None,
           units: Sequence[str] | str | None = None, raw: bool = False,
           grid_shape: tuple[int, int] | None = None) -> "Spec":
        """``spec`` with ``names``/``units`` where it leaves them open (``units`` one for all
        names, or one per name)."""
        resolved = tuple(names if names is not None else spec.names or ())
        unit = units if units is not None else spec.units
        if unit is None or not resolved:
            raise ValueError(f"channel {spec.topic}: its names and units come from the model; give them")
        per_name = (unit,) * len(resolved) if isinstance(unit, str) else tuple(unit)
        return cls(spec.topic, spec.schema, resolved, per_name, dict(attrs), raw, grid_shape)

    def offline_topic(self) -> str:
        return catalogue.offline_topic(self.topic)


def specs(steps: Sequence[LiveChannel], rate_hz: float, raw_attrs: Mapping[str, Mapping[str, str]],
          source_topics: tuple[str, ...] = (), reasons: tuple[str, ...] = (),
          commands: Mapping[str, str] | None = None) -> list[Spec]:
    """Every channel of a live recording, in writing order: the source's raw channels (of
    :data:`pipeline.catalogue.ROBOT_RAW`, ``raw_attrs``: those it has and their attributes),
    what the live steps fill (``steps``: :meth:`pipeline.live.engine.LiveEngine.channels`),
    recorded under :data:`pipeline.catalogue.LIVE_PREFIX`, and live mode's own: the frames' account
    at the stream's ``rate_hz`` and, when a source decodes topics, its decode errors
    (``source_topics`` and ``reasons``: the indices of :data:`pipeline.catalogue.DECODE_ERRORS`),
    and with ``commands`` (its attributes: the causes, the topic) the commands sent to the robot."""
    rate = {"sample_rate_hz": f"{rate_hz:g}"}
    out = [Spec.of(s, raw_attrs[s.topic], s.names or JOINTS, raw=True) for s in catalogue.ROBOT_RAW
           if s.topic in raw_attrs]
    for ch in steps:
        live = ch.spec.live
        out.append(Spec.of(live, {**ch.attrs, "description": live.description}, ch.names, ch.units,
                           grid_shape=ch.grid_shape))
    frames = catalogue.LIVE_FRAMES
    out.append(Spec.of(frames, {**rate, "description": frames.description}))
    if source_topics:
        errors = catalogue.DECODE_ERRORS
        out.append(Spec.of(errors, {"topics": json.dumps(list(source_topics)), "reasons": json.dumps(list(reasons)),
                                    "description": errors.description}))
    if commands is not None:
        command = catalogue.GUIDANCE_COMMAND
        out.append(Spec.of(command, {**commands, "description": command.description}))
    return out


def by_offline_topic(specs: Sequence[Spec]) -> dict[str, Spec]:
    """The live results' specs by their offline topics (the viewer draws them as offline's)."""
    return {s.offline_topic(): s for s in specs}
