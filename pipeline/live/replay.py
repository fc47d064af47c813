"""A live run's guidance again, from its own inputs (``pipeline validate replay REC``).

Live mode and the offline ``guidance`` stage step the same :class:`~pipeline.kernels.guidance.Guide`.
Given the inputs live mode gave it, frame by frame, the stage must give what live recorded, to
the last bits of the arithmetic: that is what "written once" means, and this checks it on any
live recording made with ``--guide record|advise|wrench``.

The inputs are live's own channels: ``/live/kinematics/q`` and ``/live/kinematics/qd`` (the
estimator's angles and speeds), ``/live/rmr/activation`` and ``/live/strain/tendon_strain``, on
the frames of ``/live/guidance/zone`` (every frame; one whose solve was skipped has no
activations, as live gave it none). At a gap in the stream longer than the session's
``max_gap_s`` live restarts, and the stage restarts on the same frames. Its parameters and the
safety profile are those the live run recorded (metadata ``live`` -> ``params``: ``guidance``
and ``@safety``), over the session's profile.

Reported per guidance channel: the largest absolute difference over the values both have, and
the values only one of them has (NaN in the other).

:func:`rerun` is the replay itself, with other settings over the recorded ones if asked
(``pipeline validate guidance DIR --set ...``: how a run's warnings would have been with another
horizon or margin, where the guidance did not move the arm).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.runner import resources
from pipeline.safety import session_max_gap_s
from pipeline.store.channel import Channel

INPUTS = (catalogue.Q, catalogue.QD, catalogue.ACTIVATION, catalogue.TENDON_STRAIN)
OUTPUTS = (catalogue.GUIDANCE_MARGIN, catalogue.GUIDANCE_ZONE, catalogue.GUIDANCE_TIME_TO_THRESHOLD,
           catalogue.GUIDANCE_WAY_BACK, catalogue.GUIDANCE_FORCE)


def _recorded_params(rec: Recording) -> dict[str, Any]:
    try:
        params = json.loads(rec.metadata.get("live", {}).get("params", ""))
    except json.JSONDecodeError:
        raise PipelineError(f"{rec.path}: metadata live.params is not the JSON a live run records") from None
    if not isinstance(params, dict) or not isinstance(params.get("guidance"), dict):
        raise PipelineError(f"{rec.path}: the live run recorded no guidance parameters (it ran without --guide)")
    return params


def _as_params(kind: Any, given: dict[str, Any], where: str) -> Any:
    """``kind`` (a frozen dataclass) from recorded JSON (tuples came back as lists)."""
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(given) - names)
    if unknown:
        raise PipelineError(f"{where}: {unknown[0]!r} is not a parameter this code knows")
    return kind(**{k: _tuples(v) for k, v in given.items()})


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _on_frames(frames_ns: np.ndarray, ch: Channel) -> Channel:
    """``ch`` on the frames ``frames_ns`` (NaN rows where it has none), under its offline topic."""
    values = np.full((len(frames_ns), len(ch.names)), np.nan)
    _, i_frames, i_ch = np.intersect1d(frames_ns, ch.log_time_ns, return_indices=True)
    values[i_frames] = ch.values[i_ch]
    offline = ch.topic.removeprefix(catalogue.LIVE_PREFIX)
    return Channel(offline, ch.schema, ch.names, ch.units, frames_ns, values, dict(ch.attrs))


def _recorded_stage(rec: Recording, settings: Sequence[str] = ()) -> Any:
    """The guidance stage with the parameters and the safety profile the live run recorded, and
    ``settings`` (``guidance.PARAM=VALUE``, ``safety.NAME=VALUE``) over them."""
    from pipeline.runner import run as runner
    from stages import registry

    params = _recorded_params(rec)
    where = f"{rec.path}: metadata live.params"
    stage = next(s for s in registry() if s.name == "guidance")
    stage = dataclasses.replace(stage, params=_as_params(type(stage.params), params["guidance"], f"{where} guidance"))
    recorded = params.get("@safety")
    if recorded is not None:
        recorded = _as_params(type(resources.PARAMS["safety"]), recorded, f"{where} @safety")
        stage = dataclasses.replace(stage, resource_params=(("safety", recorded),))
    if not settings:
        return stage
    (changed,) = runner.apply_overrides([stage], settings)  # guidance.* over the recorded parameters
    given = dict(changed.resource_params).get("safety")
    if recorded is not None and given is not None and given is not recorded:
        # The recorded profile, with this run's names over it (apply_overrides replaces it whole).
        merged = type(recorded)(tuple(sorted({**dict(recorded.given), **dict(given.given)}.items())))
        changed = dataclasses.replace(changed, resource_params=(("safety", merged),))
    return changed


def rerun(path: str | Path, settings: Sequence[str] = (), progress: Any = None
          ) -> tuple[Recording, dict[str, Channel], dict[str, Channel]]:
    """The guidance stage over the live recording ``path``'s own inputs, with the parameters it
    recorded and ``settings`` over them: the recording, live's guidance channels and the stage's
    (each by its offline topic, on the same frames)."""
    from pipeline.runner import run as runner

    rec = Recording.open(path)
    stage = _recorded_stage(rec, settings)
    missing = [s.live.topic for s in (*INPUTS, *OUTPUTS) if s.live.topic not in rec]
    if missing:
        raise PipelineError(f"{rec.path}: no channel {missing[0]} (a live recording made with --guide "
                            f"record|advise|wrench by this version has it)")
    live_out = {s.topic: rec.read(s.live.topic) for s in OUTPUTS}
    frames_ns = live_out[catalogue.GUIDANCE_ZONE.topic].log_time_ns
    inputs = {s.topic: _on_frames(frames_ns, rec.read(s.live.topic)) for s in INPUTS}
    return rec, live_out, runner.evaluate(inputs, rec.recording_metadata, [stage], progress)


def guidance(path: str, progress: Any = None) -> dict[str, Any]:
    """The guidance stage over the live recording ``path``'s own inputs, against what live recorded."""
    rec, live_out, out = rerun(path, (), progress)
    frames_ns = live_out[catalogue.GUIDANCE_ZONE.topic].log_time_ns
    gaps = int((np.diff(frames_ns) > session_max_gap_s(rec.recording_metadata) * 1e9).sum())
    report: dict[str, Any] = {"recording": str(rec.path), "frames": int(len(frames_ns)), "restarts": gaps,
                              "channels": {}}
    for s in OUTPUTS:
        live_v, again = live_out[s.topic].values, out[s.topic].values
        both = np.isfinite(live_v) & np.isfinite(again)
        report["channels"][s.live.topic] = {
            "max_abs_difference": float(np.abs(live_v[both] - again[both]).max()) if both.any() else 0.0,
            "values_compared": int(both.sum()),
            "only_one_has": int((np.isfinite(live_v) != np.isfinite(again)).sum()),
        }
    report["max_abs_difference"] = max(c["max_abs_difference"] for c in report["channels"].values())
    report["only_one_has"] = sum(c["only_one_has"] for c in report["channels"].values())
    return report
