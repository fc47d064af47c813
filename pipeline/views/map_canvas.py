"""A strain map as a picture a clinician reads: the map's cells framed by its axes in degrees
(plane of elevation across, shoulder elevation up), the unsafe zone's edge drawn white and the
pose a red dot in a white ring. Every view draws its map images here (Rerun's and Foxglove's),
so that they look alike.

The frame (ticks, labels, titles) is drawn once per grid by matplotlib into an RGB array; each map
is then coloured (:func:`pipeline.views.style.viridis_rgb`, a fixed scale), enlarged to
:data:`MAP_UPSCALE` pixels a grid node and pasted into a copy of that frame: numpy copies, no
plotting per map.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipeline.views.style import MAP_UPSCALE, viridis_rgb

# The frame around the map (pixels): room for the tick labels and the axis titles.
_LEFT, _RIGHT, _TOP, _BOTTOM = 46, 8, 8, 38
_DPI = 100
POSE_RING_PX, POSE_DOT_PX = 2.2 * MAP_UPSCALE, 1.5 * MAP_UPSCALE  # radii: seen on the dark and the bright end alike
POSE_RING, POSE_DOT = (255, 255, 255), (230, 20, 20)


class MapCanvas:
    """The frame of the maps of one grid (``pe``, ``se``: the grid's plane-of-elevation and
    shoulder-elevation nodes, deg); :meth:`images` frames maps, :meth:`pixels` says where a pose
    falls on a framed image."""

    def __init__(self, pe: np.ndarray, se: np.ndarray):
        self.pe, self.se = np.asarray(pe, dtype=float), np.asarray(se, dtype=float)
        self.map_w, self.map_h = len(self.pe) * MAP_UPSCALE, len(self.se) * MAP_UPSCALE
        self.width, self.height = _LEFT + self.map_w + _RIGHT, _TOP + self.map_h + _BOTTOM
        self.background = _frame(tuple(self.pe.tolist()), tuple(self.se.tolist()), self.width, self.height)

    def images(self, maps: np.ndarray, vmax: float, unsafe: np.ndarray | None = None) -> np.ndarray:
        """Framed RGB images (m, height, width, 3; uint8) of maps (m, n_pe, n_se; %) on the scale
        0..``vmax``, with the edge of ``unsafe`` (m, n_pe, n_se; bool) drawn white."""
        grids = np.asarray(maps).transpose(0, 2, 1)[:, ::-1]  # rows: shoulder elevation from the top down
        rgb = viridis_rgb(grids, vmax)
        m, h, w = rgb.shape[:3]
        U = MAP_UPSCALE
        big = np.broadcast_to(rgb[:, :, None, :, None], (m, h, U, w, U, 3)).reshape(m, h * U, w * U, 3)
        out = np.empty((m, self.height, self.width, 3), dtype=np.uint8)
        out[:] = self.background
        out[:, _TOP:_TOP + self.map_h, _LEFT:_LEFT + self.map_w] = big
        if unsafe is not None:
            _outline(out[:, _TOP:_TOP + self.map_h, _LEFT:_LEFT + self.map_w],
                     np.asarray(unsafe).transpose(0, 2, 1)[:, ::-1])
        return out

    def pixels(self, plane_elv_deg: np.ndarray, shoulder_elv_deg: np.ndarray) -> np.ndarray:
        """Where poses (deg) fall on a framed image: (k, 2) pixel x, y (from the top left),
        clipped to the grid's edge."""
        pe, se = self.pe, self.se
        px = ((np.clip(plane_elv_deg, pe[0], pe[-1]) - pe[0]) / (pe[1] - pe[0]) + 0.5) * MAP_UPSCALE + _LEFT
        py = ((se[-1] - np.clip(shoulder_elv_deg, se[0], se[-1])) / (se[1] - se[0]) + 0.5) * MAP_UPSCALE + _TOP
        return np.column_stack([px, py])

    def mark(self, images: np.ndarray, xy: np.ndarray) -> None:
        """Draw the pose marker (a red dot in a white ring) into framed images, one pose each
        (for a viewer that cannot draw points over an image)."""
        r = int(np.ceil(POSE_RING_PX))
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        d2 = dx * dx + dy * dy
        for image, (x, y) in zip(images, xy):
            cx, cy = int(x), int(y)
            ys, xs = cy + dy, cx + dx
            inside = (ys >= 0) & (ys < self.height) & (xs >= 0) & (xs < self.width)
            image[ys[inside & (d2 <= POSE_RING_PX ** 2)], xs[inside & (d2 <= POSE_RING_PX ** 2)]] = POSE_RING
            image[ys[inside & (d2 <= POSE_DOT_PX ** 2)], xs[inside & (d2 <= POSE_DOT_PX ** 2)]] = POSE_DOT


def unsafe_zone(maps: np.ndarray, layer: int, thresholds: list) -> np.ndarray | None:
    """(m, n_pe, n_se) where the map ``layer`` of maps (m, 9, n_pe, n_se) is over: an element's
    map over its threshold, the max where any element is over its own (the maps stage's unsafe
    poses); None without a threshold per element."""
    if len(thresholds) != maps.shape[1] - 1:
        return None
    if layer == maps.shape[1] - 1:
        return np.asarray((maps[:, :-1] > np.asarray(thresholds)[None, :, None, None]).any(axis=1))
    return np.asarray(maps[:, layer] > thresholds[layer])


def _outline(rgb: np.ndarray, unsafe: np.ndarray) -> None:
    """The unsafe zone's edge drawn white into the map areas (m, h*U, w*U, 3): the pixels of a
    cell whose neighbour on the other side of the threshold lies next to them."""
    U = MAP_UPSCALE
    cells = np.repeat(np.repeat(unsafe, U, axis=1), U, axis=2)
    edge = np.zeros_like(cells)
    edge[:, 1:, :] |= cells[:, 1:, :] != cells[:, :-1, :]
    edge[:, :-1, :] |= cells[:, 1:, :] != cells[:, :-1, :]
    edge[:, :, 1:] |= cells[:, :, 1:] != cells[:, :, :-1]
    edge[:, :, :-1] |= cells[:, :, 1:] != cells[:, :, :-1]
    rgb[edge] = 255


@lru_cache(maxsize=4)
def _frame(pe: tuple[float, ...], se: tuple[float, ...], width: int, height: int) -> np.ndarray:
    """The axes of a grid's maps, drawn once: white, ticks (:func:`_ticks`) outside the map's
    area, which is left for the maps (H, W, 3; uint8, read-only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    map_w, map_h = len(pe) * MAP_UPSCALE, len(se) * MAP_UPSCALE
    fig = plt.figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    ax = fig.add_axes((_LEFT / width, _BOTTOM / height, map_w / width, map_h / height))
    step_pe, step_se = pe[1] - pe[0], se[1] - se[0]
    ax.set_xlim(pe[0] - step_pe / 2, pe[-1] + step_pe / 2)
    ax.set_ylim(se[0] - step_se / 2, se[-1] + step_se / 2)
    ax.set_xticks(_ticks(pe))
    ax.set_yticks(_ticks(se))
    ax.tick_params(labelsize=8, direction="out", length=3, pad=1)
    ax.set_xlabel("plane of elevation (deg)", fontsize=8, labelpad=1)
    ax.set_ylabel("elevation (deg)", fontsize=8, labelpad=1)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
    frame = np.array(rgba[:height, :width, :3])
    plt.close(fig)
    frame.flags.writeable = False
    return frame


def _ticks(nodes: tuple[float, ...]) -> list[float]:
    """Every 30 deg within the grid, and each end of it that is more than 20 deg from those (so
    that no two labels run into each other)."""
    lo, hi = nodes[0], nodes[-1]
    inner = [float(v) for v in np.arange(np.ceil(lo / 30) * 30, hi + 1e-9, 30.0)]
    ends = [v for v in (lo, hi) if not inner or min(abs(v - t) for t in inner) > 20]
    return sorted(set(inner + ends))
