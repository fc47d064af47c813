"""Live results against the offline pipeline on the same raw data (``pipeline validate live``).

The offline stages are the reference; run on a finished live recording they write their channels
beside live mode's ``/live/...`` ones. What differs is what causality costs: the causal filter
lags the zero-phase one (its group delay) and its derivatives are noisier, and strain comes from
the tables rather than each frame's own equilibrium. Reported: mean absolute differences of the
activations (all muscles, and the rotator cuff) and of the tendon strains over the frames both
solved, and the lag of live behind offline, by cross-correlation of the shoulder elevation and
of the summed rotator-cuff activation.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.strain_tables import RC_ELEMENTS

from .channels import live_topic


def lag_s(reference: np.ndarray, delayed: np.ndarray, dt: float, max_lag_s: float = 0.5) -> float:
    """How long ``delayed`` lags ``reference`` (s, > 0 when it is later): the shift that makes
    them agree best (least mean squared difference over the overlap; a raw cross-correlation
    favours no shift on signals with long holds), refined by a parabola through its neighbours."""
    m = int(round(max_lag_s / dt))
    n = len(reference)
    lags = np.arange(-m, m + 1)
    cost = np.full(len(lags), np.inf)
    for j, k in enumerate(lags):
        a = reference[max(0, -k):n - max(0, k)]
        b = delayed[max(0, k):n - max(0, -k)]
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() > n // 2:
            cost[j] = np.mean((a[ok] - b[ok]) ** 2)
    i = int(np.argmin(cost))
    shift = 0.0
    if 0 < i < len(cost) - 1 and np.isfinite(cost[i - 1:i + 2]).all():
        denom = cost[i - 1] - 2 * cost[i] + cost[i + 1]
        shift = 0.5 * (cost[i - 1] - cost[i + 1]) / denom if denom > 0 else 0.0
    return float((lags[i] + shift) * dt)


def compare(rec: Recording) -> dict:
    """Live against offline channels of one recording (both must be present)."""
    needed = ["/kinematics/q", "/rmr/activation", "/strain/tendon_strain"]
    for topic in needed:
        if topic not in rec or live_topic(topic) not in rec:
            missing = topic if topic not in rec else live_topic(topic)
            raise PipelineError(f"{rec.path}: no channel {missing} (a finished live recording, processed with "
                                f"`pipeline run`, has both)")
    q_off, q_live = rec.read("/kinematics/q"), rec.read(live_topic("/kinematics/q"))
    a_off, a_live = rec.read("/rmr/activation"), rec.read(live_topic("/rmr/activation"))
    s_off, s_live = rec.read("/strain/tendon_strain"), rec.read(live_topic("/strain/tendon_strain"))
    # Frames in common (a live recording may have skipped or dropped some).
    common, i_off, i_live = np.intersect1d(a_off.log_time_ns, a_live.log_time_ns, return_indices=True)
    if len(common) < 10:
        raise PipelineError(f"{rec.path}: live and offline channels share {len(common)} frames")
    order = [a_off.names.index(n) for n in a_live.names]
    A_off, A_live = a_off.values[i_off][:, order], a_live.values[i_live]
    both = np.isfinite(A_off).all(axis=1) & np.isfinite(A_live).all(axis=1)
    rc = [a_live.names.index(n) for n in RC_ELEMENTS]
    _, j_off, j_live = np.intersect1d(s_off.log_time_ns, s_live.log_time_ns, return_indices=True)
    S_off, S_live = s_off.values[j_off], s_live.values[j_live]
    s_both = np.isfinite(S_off).all(axis=1) & np.isfinite(S_live).all(axis=1)
    _, k_off, k_live = np.intersect1d(q_off.log_time_ns, q_live.log_time_ns, return_indices=True)
    dt = float(np.median(np.diff(q_live.time)))
    se = q_off.names.index("shoulder_elv")
    q_lag = lag_s(q_off.values[k_off, se], q_live.values[k_live, se], dt)
    a_lag = lag_s(A_off[:, rc].sum(axis=1), A_live[:, rc].sum(axis=1), dt)
    err = np.abs(A_live[both] - A_off[both])
    s_err = np.abs(S_live[s_both] - S_off[s_both])
    return {
        "recording": str(rec.path),
        "frames": int(len(common)),
        "frames_compared": int(both.sum()),
        "kinematics_filter": q_off.attrs.get("filter", ""),
        "activation_mae": float(err.mean()),
        "activation_mae_rotator_cuff": float(err[:, rc].mean()),
        "activation_mae_by_element": {n: float(err[:, i].mean()) for n, i in zip(RC_ELEMENTS, rc)},
        "activation_max_abs": float(err.max()),
        "strain_mae_pct": float(s_err.mean()),
        "strain_max_abs_pct": float(s_err.max()),
        "strain_mae_by_element_pct": {n: float(s_err[:, i].mean()) for i, n in enumerate(s_live.names)},
        "lag_s_shoulder_elv": q_lag,
        "lag_s_rotator_cuff_activation": a_lag,
        "group_delay_s_at_1hz": float(rec.metadata.get("live", {}).get("group_delay_s_at_1hz", "nan")),
    }
