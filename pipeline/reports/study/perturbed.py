"""Perturbed models: the marker-uncertainty models of Belli et al. 2023 (rmr-solver,
``Code/Model Perturbation/perturb_models.m``).

Every model marker but the three that define the glenohumeral stability cone
(:data:`pipeline.models.model_input.GH_MARKERS`) is moved by an offset drawn uniformly from a sphere of
radius ``max_radius_m``: uniform in the enclosing cube, drawn again while outside the sphere, as
the published script does. The same offsets go onto the unloaded and the 2 kg model (the
published pipeline perturbed the unloaded one and then added the load), so one perturbed model
is one draw applied to both.

Draw ``index`` comes from its own random stream, ``numpy.random.default_rng([seed, index])``:
a draw does not depend on which draws were made before it, by whom, or in what order, so a study
is reproducible from its seed whatever the number of workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from pipeline.store import atomic
from pipeline.models import model, model_input
from pipeline.errors import PipelineError

UNPERTURBED = model_input.GH_MARKERS


def offsets(markers: Sequence[str], seed: int, index: int, max_radius_m: float) -> np.ndarray:
    """Draw ``index``'s offsets (len(markers), 3) in metres: zero for the unperturbed markers,
    each other one uniform in the ball of radius ``max_radius_m`` (rejection from the cube, in the
    order of ``markers``)."""
    rng = np.random.default_rng([seed, index])
    out = np.zeros((len(markers), 3))
    for i, name in enumerate(markers):
        if name in UNPERTURBED:
            continue
        d = np.full(3, max_radius_m)
        while np.linalg.norm(d) > max_radius_m:  # the published loop: a draw outside the sphere is redrawn
            d = rng.uniform(-max_radius_m, max_radius_m, 3)
        out[i] = d
    return out


@dataclass(frozen=True)
class Draw:
    """One perturbed model: its draw index and the files of its two load conditions."""

    index: int
    files: dict[str, Path]  # "no-load", "2kg" -> .osim

    def file_for(self, load_kg: float) -> Path:
        return self.files["2kg" if load_kg else "no-load"]


def write(generic: Path, out: Path, markers: Sequence[str], shift: np.ndarray) -> Path:
    """``generic`` with each named marker's location (in its body's frame) moved by its row of
    ``shift``, written to ``out`` atomically (a reader never sees half a model)."""
    osim = model.opensim()
    mdl = model.load_private(generic)
    marker_set = mdl.updMarkerSet()
    for name, d in zip(markers, shift):
        if not marker_set.contains(name):
            raise PipelineError(f"{generic}: has no marker {name} (the perturbed models move the same markers in each load condition)")
        m = marker_set.get(name)
        loc = m.get_location()
        m.set_location(osim.Vec3(loc.get(0) + float(d[0]), loc.get(1) + float(d[1]), loc.get(2) + float(d[2])))
    mdl.finalizeConnections()
    with atomic.replacing(out) as tmp:
        mdl.printToXML(str(tmp))
    return out


def make(index: int, seed: int, max_radius_m: float, folder: Path) -> Draw:
    """Write draw ``index``'s two models into ``folder`` (``draw-0007-no-load.osim``, ...), or
    keep them when they are there from the same draw (a resumed study)."""
    generics = {name: model_input.resolve(name) for name in model_input.DATASET_MODELS}
    markers = model.info(generics["no-load"]).markers
    shift = offsets(markers, seed, index, max_radius_m)
    files = {}
    for name, generic in generics.items():
        out = folder / f"draw-{index:04d}-{name}.osim"
        stamp = out.with_suffix(".draw")
        expected = f"seed={seed} index={index} max_radius_m={max_radius_m!r} generic={model.sha256_file(generic)}\n"
        if not (out.is_file() and stamp.is_file() and stamp.read_text() == expected):
            write(generic, out, markers, shift)
            stamp.write_text(expected)
        files[name] = out
    return Draw(index, files)
