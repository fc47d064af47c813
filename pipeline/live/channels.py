"""The channels of a live recording: the robot's raw topics as they arrived, and live mode's
results under ``/live/`` with the same names, schemas and units as the offline stages' channels.

Every channel's identity (topic, schema, names, units, description) is the catalogue's
(:mod:`pipeline.catalogue`: :data:`~pipeline.catalogue.ROBOT_RAW`,
:data:`~pipeline.catalogue.LIVE_RESULTS` as ``spec.live``, :data:`~pipeline.catalogue.LIVE_FRAMES`,
:data:`~pipeline.catalogue.DECODE_ERRORS`); what is computed here is only what a session adds to
it: the names the model gives (coordinates, muscles), the stream's rate, the filter, the grid's
axes.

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
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from pipeline import catalogue
from pipeline.catalogue import ChannelSpec
from pipeline.kernels.lbr import JOINTS

if TYPE_CHECKING:
    from pipeline.live.engine import StageParams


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


def specs(coordinates: tuple[str, ...], coordinate_units: tuple[str, ...], actuators: tuple[str, ...],
          n_muscles: int, rate_hz: float, tables: Any, stage_params: "StageParams",
          raw_attrs: Mapping[str, Mapping[str, str]], source_topics: tuple[str, ...] = (),
          reasons: tuple[str, ...] = ()) -> list[Spec]:
    """Every channel of a live recording, in writing order. ``raw_attrs``: the source's raw
    channels (of :data:`pipeline.catalogue.ROBOT_RAW`) and their attributes; ``rate_hz``: the
    stream's frame rate, as recognised from its stamps; ``tables``: the strain tables (their
    grid's axes); ``source_topics`` and ``reasons``: the indices of
    :data:`pipeline.catalogue.DECODE_ERRORS` (the channel is there when a source decodes topics)."""
    rate = {"sample_rate_hz": f"{rate_hz:g}"}
    kp, sp, mp = stage_params.kinematics, stage_params.strain, stage_params.maps
    out = [Spec.of(s, raw_attrs[s.topic], s.names or JOINTS, raw=True) for s in catalogue.ROBOT_RAW
           if s.topic in raw_attrs]
    # The filter attribute says "causal" whatever the estimator, as live recordings always have.
    filt = {**rate, "filter": "causal", "cutoff_hz": repr(kp.cutoff_hz), "filter_order": str(kp.filter_order)}
    solver = {**rate, "solver": "clarabel"}
    strain_common = {**rate, "path_model": sp.path_model, "girdle": "default", "method": "tables"}
    grid_axes = {"plane_elv_deg": json.dumps(tables.pe.tolist()), "shoulder_elv_deg": json.dumps(tables.se.tolist())}
    map_common = {"path_model": sp.path_model, "threshold_pct": json.dumps(list(mp.threshold_pct)),
                  "elements": json.dumps(list(catalogue.RC_ELEMENTS))}
    grid = (len(tables.pe), len(tables.se))
    # Per result of catalogue.LIVE_RESULTS: (attributes, names where the model gives them, units).
    results: dict[ChannelSpec, tuple[dict[str, str], Sequence[str] | None, Sequence[str] | None]] = {
        catalogue.Q: (filt, coordinates, coordinate_units),
        catalogue.ELBOW_WRENCH: ({**rate, "frame": "elbow"}, None, None),
        catalogue.ACTIVATION: (solver, actuators[:n_muscles], None),
        catalogue.RESERVE_CONTROL: (solver, actuators[n_muscles:], None),
        catalogue.GH_FORCE: ({**rate, "frame": "ground"}, None, None),
        catalogue.SOLVER: (rate, None, None),
        catalogue.TENDON_STRAIN: (strain_common, None, None),
        catalogue.MAP_POSE: (map_common, None, None),
        catalogue.MAP_STRAIN: ({**map_common, **grid_axes, "quantum": repr(mp.quantum_pct), "rate_hz": repr(mp.rate_hz)},
                               None, None),
        catalogue.MAP_UNSAFE: ({**map_common, **grid_axes, "quantum": "1",
                                "bits": json.dumps(list(catalogue.RC_ELEMENTS))}, None, None),
        catalogue.THRESHOLD_CROSSINGS: (map_common, None, None),
    }
    for offline in catalogue.LIVE_RESULTS:
        attrs, names, units = results[offline]
        live = offline.live
        grid_shape = grid if offline in (catalogue.MAP_STRAIN, catalogue.MAP_UNSAFE) else None
        out.append(Spec.of(live, {**attrs, "description": live.description}, names, units, grid_shape=grid_shape))
    frames = catalogue.LIVE_FRAMES
    out.append(Spec.of(frames, {**rate, "description": frames.description}))
    if source_topics:
        errors = catalogue.DECODE_ERRORS
        out.append(Spec.of(errors, {"topics": json.dumps(list(source_topics)), "reasons": json.dumps(list(reasons)),
                                    "description": errors.description}))
    return out


def by_offline_topic(specs: Sequence[Spec]) -> dict[str, Spec]:
    """The live results' specs by their offline topics (the viewer draws them as offline's)."""
    return {s.offline_topic(): s for s in specs}
