"""How a view looks: its fixed colours and scales, the colour maps, the map legend and the saved
layout (blueprint). Fixed, so that every recording's view looks alike and two views compare."""

from __future__ import annotations

import io
from typing import Any, Sequence

import numpy as np

from pipeline.errors import PipelineError
from pipeline.models.strain_tables import RC_ELEMENTS

APPLICATION_ID = "shoulder-strain"
BONE_COLOR = (227, 218, 201)
FORCE_MM_PER_N = 0.2  # GH force arrow: 1 mm per 5 N
ELBOW_MM_PER_N = 2.0
MAP_UPSCALE = 4  # map pixels per grid node: large enough for the pose marker to sit on a cell
MAP_BLOCK = 100  # maps coloured and sent at a time: 8 MB of RGB (184 x 148) per map entity
LARGER_MUSCLES = ("DeltoideusClavicle_A", "DeltoideusScapula_M", "DeltoideusScapula_P", "PectoralisMajorClavicle_S",
                  "PectoralisMajorThorax_M", "LatissimusDorsi_M", "TeresMajor", "TrapeziusScapula_M",
                  "SerratusAnterior_M", "BIC_long", "TRIlong")
ELEMENTS = RC_ELEMENTS + ("max",)  # the maps a view can show beside the max
# Each rotator-cuff element's colour in every view and report: Okabe & Ito's eight (2008),
# distinct for colour-blind readers, in RC_ELEMENTS' order (the two infraspinatus elements
# orange and sky blue, never two near shades).
ELEMENT_COLOURS = ((230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178), (213, 94, 0),
                   (204, 121, 167), (0, 0, 0))
# The strain maps' colour scale, 0 to this (%), in every view, offline and live: fixed, so that
# two sessions compare by eye (a strain above it shows as its top colour).
MAP_SCALE_PCT = 6.0
THRESHOLD_COLOUR = (176, 0, 32)
FORCE_COLOUR = (60, 60, 60)


def check_element(element: str) -> None:
    """Refuse a map name the view cannot show (before anything is written)."""
    if element not in ELEMENTS:
        raise PipelineError(f"option --element: unknown element {element!r} (one of {', '.join(RC_ELEMENTS)}, max)")


def activation_colors(a: np.ndarray) -> np.ndarray:
    """RGB (uint8) for activations 0..1: light grey at 0, red at 1 (NaN: dark grey)."""
    a = np.asarray(a, dtype=float)
    low, high = np.array([175.0, 175.0, 190.0]), np.array([220.0, 30.0, 30.0])
    t = np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0)[..., None]
    rgb = low + (high - low) * t
    rgb[np.isnan(a)] = (90.0, 90.0, 90.0)
    return rgb.astype(np.uint8)


def viridis_rgb(values: np.ndarray, vmax: float) -> np.ndarray:
    """RGB (uint8) of strain values (%) on the viridis scale from 0 to ``vmax``."""
    from matplotlib import colormaps

    return (colormaps["viridis"](np.clip(values / vmax, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


def legend_png(vmax: float, pe: np.ndarray, se: np.ndarray) -> bytes:
    """The map legend as a PNG: the colour scale 0..``vmax`` (%) and the grid's axes (deg).
    Rerun's colour-mapped images show no legend, so one is rendered."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(4.0, 1.5), dpi=100)
    ax = fig.add_axes((0.06, 0.62, 0.88, 0.2))
    ax.imshow(np.linspace(0, vmax, 256)[None, :], aspect="auto", cmap="viridis", extent=(0, vmax, 0, 1))
    ax.set_yticks([])
    ax.set_title("tendon strain (%)", fontsize=11, pad=3)
    ax.tick_params(labelsize=10)
    fig.text(0.06, 0.2, f"x: plane of elevation {pe[0]:g} to {pe[-1]:g} deg", fontsize=9)
    fig.text(0.06, 0.05, f"y: elevation {se[0]:g} to {se[-1]:g} deg (up); dot: the pose; white line: unsafe edge",
             fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def blueprint(element: str, look_at: np.ndarray | None = None, series: Sequence[str] = (),
              strain_top_pct: float | None = None) -> Any:
    """The saved layout, two tabs. The physiotherapist's, shown first: the 3-D shoulder, the
    session's header, the tendon strains against their thresholds, the interaction force, the
    map of ``element`` with its legend, and the events. The engineer's: the 3-D shoulder, every
    time series (angles, activations, strains, the GH cone, the solver, and one plot per topic of
    ``series``, the plugins' channels), both maps (``element``'s and the max), legend and events.
    The camera is aimed at ``look_at`` (m, ground); the strain plots' axis runs from 0 to
    ``strain_top_pct`` (None: the viewer's own range)."""
    import rerun.blueprint as rrb

    def eye() -> Any:
        if look_at is None:
            return None
        # From the front, right and a little above the shoulder (OpenSim: x anterior, y up, z right).
        return rrb.EyeControls3D(position=look_at + np.array([0.42, 0.08, 0.5]),
                                 look_target=look_at + np.array([0.0, -0.12, 0.0]), eye_up=(0.0, 1.0, 0.0))

    def strain_axis() -> Any:
        return None if strain_top_pct is None else rrb.ScalarAxis(range=(0.0, strain_top_pct))

    clinician = rrb.Horizontal(
        rrb.Spatial3DView(name="shoulder", origin="/shoulder", eye_controls=eye()),
        rrb.Vertical(
            rrb.TextDocumentView(name="session", origin="/recording"),
            rrb.TimeSeriesView(name="tendon strain (%) and thresholds", origin="/plots/strain", axis_y=strain_axis()),
            rrb.TimeSeriesView(name="interaction force at the elbow (N)", origin="/plots/force"),
            row_shares=[1.7, 4.6, 1.7],
        ),
        rrb.Vertical(
            rrb.Spatial2DView(name=f"strain map: {element}", origin=f"/maps/{element}"),
            rrb.Spatial2DView(name="strain scale", origin="/maps/legend"),
            rrb.TextLogView(name="events", origin="/events"),
            row_shares=[4, 1.8, 3],
        ),
        column_shares=[4, 3, 2.2],
        name="for the physiotherapist",
    )
    engineer = rrb.Horizontal(
        rrb.Spatial3DView(name="shoulder", origin="/shoulder", eye_controls=eye()),
        rrb.Vertical(
            rrb.TimeSeriesView(name="glenohumeral angles (deg)", origin="/plots/gh_angles"),
            rrb.TimeSeriesView(name="activation", origin="/plots/activation"),
            rrb.TimeSeriesView(name="tendon strain (%)", origin="/plots/strain", axis_y=strain_axis()),
            rrb.TimeSeriesView(name="GH force angle vs cone limit (deg)", origin="/plots/gh_cone"),
            rrb.TimeSeriesView(name="solver", origin="/plots/solver"),
            *(rrb.TimeSeriesView(name=topic, origin=topic) for topic in series),  # auto_views off: unlisted, unseen
        ),
        rrb.Vertical(
            rrb.Spatial2DView(name=f"strain map: {element}", origin=f"/maps/{element}"),
            rrb.Spatial2DView(name="strain map: max of the 8", origin="/maps/max"),
            rrb.Spatial2DView(name="strain scale", origin="/maps/legend"),
            rrb.TextLogView(name="events", origin="/events"),
            row_shares=[4, 4, 1.8, 3],
        ),
        column_shares=[4, 3, 2.2],
        name="for the engineer",
    )
    return rrb.Blueprint(
        rrb.Tabs(clinician, engineer, active_tab=0),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_views=False,
    )
