"""Patient-specific models: the thoracoscapular model scaled with OpenSim's ScaleTool.

Scale factors (one per body, the same along x, y and z) come, in rising priority, from

1. ``height_m``: every body by ``height / H0``;
2. a static marker pose (``static``, a .trc and a time range): OpenSim's measurement-based
   scaling, the mean ratio of measured to model marker distances over the time range, for the
   bodies the dataset's nine markers measure: thorax (centijc7-centpxt8), scapula and clavicle
   (the acromial angle, the trigonum spinae and the inferior angle: aa-ts, aa-ai, ts-ai),
   humerus (gu-centelbow). The forearm has no markers: it takes the humerus's factor;
3. ``upper_arm_m`` (the humerus: glenohumeral centre to elbow centre; a robot session's
   shoulder calibration measures it, ``pipeline calibrate shoulder``'s ``radius_m`` with the
   brace on the elbow) and ``forearm_m`` (ulna, radius and hand: elbow centre to wrist centre).

Masses keep their distribution (``preserve_mass_distribution``): with ``mass_kg`` every body's
mass is multiplied by ``mass / M0``, else left alone. OpenSim's own post-scaling scales every
muscle's optimal fibre length and tendon slack length by its path's change in length, and the
path points, wrap objects, joint frames, markers and meshes with their bodies.

The generic model is one subject; its height H0 and mass M0 are not in the model, so they are
taken from it by Winter's segment tables (Winter 2009, Biomechanics and Motor Control of Human
Movement, Table 4.1): M0 = the arm's segment masses / (0.028 + 0.016 + 0.006), H0 = (upper arm
+ forearm) / (0.186 + 0.146). :func:`reference` reports them and the model's segment lengths.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.models import model
from pipeline.errors import PipelineError

BODIES = ("thorax", "clavicle", "scapula", "humerus", "ulna", "radius", "hand")
FOREARM = ("ulna", "radius", "hand")
# Winter 2009, Table 4.1: segment mass / body mass and segment length / height.
MASS_FRACTION = {"humerus": 0.028, "forearm": 0.016, "hand": 0.006}
LENGTH_FRACTION = {"upper_arm": 0.186, "forearm": 0.146}
# Marker pairs per measurement (the dataset's .trc markers), and the bodies each one scales.
MEASUREMENTS = {
    "thorax": ((("centijc7", "centpxt8"),), ("thorax",)),
    "scapula": ((("aa", "ts"), ("aa", "ai"), ("ts", "ai")), ("scapula", "clavicle")),
    "humerus": ((("gu", "centelbow"),), ("humerus",)),
}


@dataclass(frozen=True)
class Static:
    """A static marker pose: the .trc file and the time range (s) to average over."""

    trc: Path
    t0: float
    t1: float


# What a person can measure (option: minimum, maximum, unit): a child to the heaviest adults,
# a toddler's arm to the longest; beyond them the number is a typing mistake (or mm for m).
RANGES: dict[str, tuple[float, float, str]] = {
    "--mass": (1.0, 500.0, "kg"),
    "--height": (0.5, 2.75, "m"),
    "--upper-arm-length": (0.1, 0.6, "m (glenohumeral centre to elbow centre)"),
    "--forearm-length": (0.08, 0.5, "m (elbow centre to wrist centre)"),
}


@dataclass(frozen=True)
class Patient:
    """What is known of the patient (None: not known); lengths in m, mass in kg."""

    mass_kg: float | None = None
    height_m: float | None = None
    upper_arm_m: float | None = None
    forearm_m: float | None = None
    static: Static | None = None

    def check(self) -> None:
        for name, value in (("--mass", self.mass_kg), ("--height", self.height_m),
                            ("--upper-arm-length", self.upper_arm_m), ("--forearm-length", self.forearm_m)):
            if value is None:
                continue
            if not (math.isfinite(value) and value > 0):
                raise PipelineError(f"option {name} {value}: must be a positive number")
            low, high, unit = RANGES[name]
            if not low <= value <= high:
                raise PipelineError(f"option {name} {value:g}: must be {low:g} to {high:g} {unit}")
        if self.static is not None and not (math.isfinite(self.static.t0) and math.isfinite(self.static.t1)
                                            and self.static.t0 < self.static.t1):
            raise PipelineError(f"option --time-range {self.static.t0},{self.static.t1}: must be T0,T1 with T0 < T1")


@dataclass(frozen=True)
class Reference:
    """The generic model's subject, as Winter's tables read it off the model."""

    upper_arm_m: float
    forearm_m: float
    mass_kg: float  # M0
    height_m: float  # H0
    model_mass_kg: float  # what the model's bodies weigh together


@dataclass
class Scaled:
    """What :func:`scale` did: the factor per body and the masses before and after."""

    out: Path
    factors: dict[str, float]
    source: dict[str, str]  # per body: where its factor came from
    reference: Reference
    model_mass_kg: float
    upper_arm_m: float
    forearm_m: float
    measured: dict[str, float] = field(default_factory=dict)


def _point(frame, state) -> np.ndarray:
    v = frame.getPositionInGround(state)
    return np.array([v.get(i) for i in range(3)])


def _segments(mdl, state) -> tuple[float, float]:
    joints = mdl.getJointSet()
    gh, elbow, wrist = (_point(joints.get(n).getChildFrame(), state) for n in ("GlenoHumeral", "elbow", "rc"))
    return float(np.linalg.norm(elbow - gh)), float(np.linalg.norm(wrist - elbow))


def reference(path: Path) -> Reference:
    """The generic model's segment lengths and the subject Winter's tables give them."""
    mdl, state = model.load(path)
    upper, fore = _segments(mdl, state)
    bodies = mdl.getBodySet()
    arm = (bodies.get("humerus").getMass() + bodies.get("ulna").getMass() + bodies.get("radius").getMass()
           + bodies.get("hand").getMass())
    return Reference(upper, fore, arm / sum(MASS_FRACTION.values()), (upper + fore) / sum(LENGTH_FRACTION.values()),
                     float(mdl.getTotalMass(state)))


def factors(ref: Reference, patient: Patient, measured: dict[str, float]) -> tuple[dict[str, float], dict[str, str]]:
    """The factor of every body and where it came from (see the module's docstring)."""
    f = {b: 1.0 for b in BODIES}
    why = {b: "generic" for b in BODIES}
    if patient.height_m is not None:
        for b in BODIES:
            f[b], why[b] = patient.height_m / ref.height_m, "height"
    for name, (_, bodies) in MEASUREMENTS.items():
        if name in measured:
            for b in bodies:
                f[b], why[b] = measured[name], f"static {name}"
    if "humerus" in measured:
        for b in FOREARM:
            f[b], why[b] = measured["humerus"], "static humerus"
    if patient.upper_arm_m is not None:
        f["humerus"], why["humerus"] = patient.upper_arm_m / ref.upper_arm_m, "upper-arm length"
    if patient.forearm_m is not None:
        for b in FOREARM:
            f[b], why[b] = patient.forearm_m / ref.forearm_m, "forearm length"
    return f, why


def _measure(osim, mdl, static: Static) -> dict[str, float]:
    """OpenSim's measurement-based factors from the static pose (ModelScaler, measurements only)."""
    scaler = osim.ModelScaler()
    scaler.setApply(True)
    for name, (pairs, bodies) in MEASUREMENTS.items():
        m = osim.Measurement()
        m.setName(name)
        for a, b in pairs:
            m.getMarkerPairSet().cloneAndAppend(osim.MarkerPair(a, b))
        for body in bodies:
            bs = osim.BodyScale()
            bs.setName(body)
            axes = osim.ArrayStr()
            for axis in ("X", "Y", "Z"):
                axes.append(axis)
            bs.setAxisNames(axes)
            m.getBodyScaleSet().cloneAndAppend(bs)
        scaler.addMeasurement(m)
    # The project's reader first: a damaged .trc is its FILE:LINE error, not OpenSim's exception.
    from pipeline.sources.formats import read_trc

    read_trc(static.trc)
    try:
        markers = osim.MarkerData(str(static.trc))
    except RuntimeError as exc:  # what the project's reader accepts and OpenSim's does not
        raise PipelineError(f"{static.trc}: OpenSim cannot read the marker file "
                            f"({str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__})") from None
    first, last = markers.getStartFrameTime(), markers.getLastFrameTime()
    if static.t0 < first - 1e-9 or static.t1 > last + 1e-9:
        raise PipelineError(f"{static.trc}: option --time-range {static.t0},{static.t1} is outside the file's "
                            f"{first:g}-{last:g} s")
    markers.convertToUnits(mdl.getLengthUnits())
    state = mdl.initSystem()
    measured = {}
    for i in range(scaler.getMeasurementSet().getSize()):
        m = scaler.getMeasurementSet().get(i)
        value = scaler.computeMeasurementScaleFactor(state, mdl, markers, m)
        if not (math.isfinite(value) and value > 0):
            raise PipelineError(f"{static.trc}: measurement {m.getName()} gives no scale factor (are its markers "
                                f"{', '.join(sorted({p for ps in MEASUREMENTS[m.getName()][0] for p in ps}))} there?)")
        measured[m.getName()] = float(value)
    return measured


def scale(generic: Path, out: Path, patient: Patient) -> Scaled:
    """Write the model ``generic`` scaled to ``patient`` at ``out`` (through OpenSim's ScaleTool)."""
    patient.check()
    osim = model.opensim()
    ref = reference(generic)
    measured = _measure(osim, model.load_private(generic), patient.static) if patient.static else {}
    per_body, why = factors(ref, patient, measured)

    tool = osim.ScaleTool()
    tool.setName(out.stem)
    tool.getGenericModelMaker().setModelFileName(str(Path(generic).resolve()))
    final_mass = ref.model_mass_kg * patient.mass_kg / ref.mass_kg if patient.mass_kg is not None else -1.0
    tool.setSubjectMass(final_mass)
    scaler = tool.getModelScaler()
    scaler.setApply(True)
    order = osim.ArrayStr()
    order.append("manualScale")
    scaler.setScalingOrder(order)
    scaler.setPreserveMassDist(True)
    for body in BODIES:
        s = osim.Scale()
        s.setSegmentName(body)
        s.setScaleFactors(osim.Vec3(per_body[body], per_body[body], per_body[body]))
        s.setApply(True)
        scaler.getScaleSet().cloneAndAppend(s)
    tool.getMarkerPlacer().setApply(False)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.") as tmp:
        partial = Path(tmp) / out.name
        scaler.setOutputModelFileName(str(partial))
        try:
            tool.run()  # False without marker placement, which is off: the model is written before it
        except Exception as exc:  # OpenSim raises RuntimeError subclasses with multi-line text
            raise PipelineError(f"{generic}: OpenSim's ScaleTool failed ({str(exc).strip().splitlines()[0]})") from None
        if not partial.is_file():
            raise PipelineError(f"{generic}: OpenSim's ScaleTool wrote no model")
        partial.replace(out)
    mdl, state = model.load(out)
    upper, fore = _segments(mdl, state)
    return Scaled(out, per_body, why, ref, float(mdl.getTotalMass(state)), upper, fore, measured)
