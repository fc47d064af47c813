"""Wrapping-artefact census: OpenSim's l_MT along fine scans, before and after the repair.

Lines through the pose grid along each glenohumeral axis at 0.25 deg: every 5th plane of
elevation and shoulder elevation node (20 deg) and every 6th axial rotation node (24 deg), so
224 lines and about 150,000 poses. Smooth geometry changes l_MT by at most 0.12 mm per 0.25 deg
step (the largest step of the three elements without two wraps in series, measured), so a step
above :data:`JUMP_M` (1 mm) is a jump the geometry does not explain; steps above
:data:`STEP_M` (0.3 mm) are counted too, since smaller artefacts exist.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.kernels.tables import StrainTables
from pipeline.models.strain_tables import RC_ELEMENTS, opensim_lengths

SCAN_STEP_DEG = 0.25
JUMP_M = 0.001
STEP_M = 0.0003
AGREE_M = 0.0005
SUBSAMPLE = (5, 5, 6)  # fixed-axis node strides: 20, 20, 24 deg
_SHORT = ("pe", "se", "ar")


@dataclass(frozen=True)
class Line:
    axis: int  # 0 pe, 1 se, 2 ar
    fixed: tuple[float, float, float]  # the other two angles (deg); NaN on the scanned axis
    poses: np.ndarray  # (n, 3) deg


def scan_lines(tables: StrainTables, step: float = SCAN_STEP_DEG) -> list[Line]:
    axes = (tables.pe, tables.se, tables.ar)
    lines = []
    for axis in range(3):
        fine = np.arange(axes[axis][0], axes[axis][-1] + step / 2, step)
        others = [d for d in range(3) if d != axis]
        for u in axes[others[0]][::SUBSAMPLE[others[0]]]:
            for v in axes[others[1]][::SUBSAMPLE[others[1]]]:
                poses = np.empty((len(fine), 3))
                poses[:, axis] = fine
                poses[:, others[0]] = u
                poses[:, others[1]] = v
                fixed = [np.nan] * 3
                fixed[others[0]], fixed[others[1]] = float(u), float(v)
                lines.append(Line(axis, (fixed[0], fixed[1], fixed[2]), poses))
    return lines


def _locally_continuous(values: np.ndarray, half: int = 4) -> np.ndarray:
    """Samples with no step above STEP_M within +-half samples (1 deg) along the line."""
    bad = np.abs(np.diff(values)) > STEP_M
    near = np.zeros(len(values), dtype=bool)
    for i in np.nonzero(bad)[0].tolist():
        near[max(0, i - half + 1):i + half + 1] = True
    return ~near


def census(model_file: Path, tables: StrainTables, progress: Callable[[int, int], None] | None = None) -> dict:
    """The census of jumps in OpenSim's paths (``before``) and in the repaired path model
    (``after``) on the same scan lines, per element."""
    lines = scan_lines(tables)
    poses = np.concatenate([ln.poses for ln in lines])
    opensim = opensim_lengths(model_file, poses, progress)
    repaired = tables.lengths(poses, "repaired")
    # A sample counts as "kept" when all 8 grid nodes around it keep OpenSim's value.
    idx = tables.grid_index(poses)
    lo = [np.clip(np.floor(idx[d]).astype(int), 0, n - 2) for d, n in enumerate(tables.replaced.shape[:3])]
    kept = np.ones((len(poses), len(RC_ELEMENTS)), dtype=bool)
    for corner in range(8):
        i, j, k = (lo[d] + ((corner >> d) & 1) for d in range(3))
        kept &= ~tables.replaced[i, j, k]
    before, after = {}, {}
    bounds = np.cumsum([0] + [len(ln.poses) for ln in lines])
    for e, name in enumerate(RC_ELEMENTS):
        jumps, small, jump_sizes, lines_hit, by_axis = 0, 0, [], 0, [0, 0, 0]
        r_jumps, r_small, r_max = 0, 0, 0.0
        cont = agree = cont_kept = agree_kept = 0
        errors_kept = []
        for ln, a, b in zip(lines, bounds[:-1], bounds[1:]):
            o, r = opensim[a:b, e], repaired[a:b, e]
            d = np.abs(np.diff(o))
            big = d > JUMP_M
            jumps += int(big.sum())
            small += int((d > STEP_M).sum())
            by_axis[ln.axis] += int(big.sum())
            lines_hit += bool(big.any())
            jump_sizes.extend(d[big].tolist())
            dr = np.abs(np.diff(r))
            r_jumps += int((dr > JUMP_M).sum())
            r_small += int((dr > STEP_M).sum())
            r_max = max(r_max, float(dr.max()))
            c = _locally_continuous(o)
            err = np.abs(r - o)
            cont += int(c.sum())
            agree += int((err[c] <= AGREE_M).sum())
            ck = c & kept[a:b, e]
            cont_kept += int(ck.sum())
            agree_kept += int((err[ck] <= AGREE_M).sum())
            errors_kept.append(err[ck])
        sizes = np.array(jump_sizes) * 1000
        before[name] = {"steps": jumps, "steps_over_0_3mm": small, "lines": lines_hit,
                        "by_axis": dict(zip(_SHORT, by_axis)),
                        "max_mm": round(float(sizes.max()), 2) if sizes.size else 0.0,
                        "median_mm": round(float(np.median(sizes)), 2) if sizes.size else 0.0,
                        "nodes_replaced": int(tables.replaced[..., e].sum())}
        ek = np.concatenate(errors_kept)
        after[name] = {"unexplained": r_jumps, "steps_over_0_3mm": r_small, "max_step_mm": round(r_max * 1000, 3),
                       "continuous_samples": cont,
                       "within_0_5mm": round(agree / max(cont, 1), 5),
                       "continuous_samples_kept": cont_kept,
                       "within_0_5mm_kept": round(agree_kept / max(cont_kept, 1), 5),
                       "max_error_kept_mm": round(float(ek.max()) * 1000, 3) if ek.size else 0.0}
    return {
        "lines": len(lines), "poses": int(len(poses)), "step_deg": SCAN_STEP_DEG, "jump_mm": JUMP_M * 1000,
        "before": before,
        "after": {"unexplained": int(sum(v["unexplained"] for v in after.values())), "elements": after},
    }
