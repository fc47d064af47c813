"""Strain-map figures: a plane of elevation x shoulder elevation heat map with a colour bar, as
the thesis' Fig. 3 and 9 (x: plane of elevation, y: shoulder elevation, both in degrees)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

CMAP = "viridis"  # perceptually uniform, readable in grey and by colour-blind viewers


def render(strain: np.ndarray, pe_deg: np.ndarray, se_deg: np.ndarray, out: Path, *, title: str,
           vmax: float | None = None, mark: tuple[float, float] | None = None,
           threshold: float | None = None, slack: np.ndarray | None = None) -> Path:
    """Write one map (n_pe x n_se array, %) as a PNG.

    ``mark`` draws the current pose (PE, SE in deg); ``threshold`` draws the contour where the
    strain crosses it (%); ``slack`` (bool array like ``strain``) hatches slack tendons.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=110)
    step_pe, step_se = pe_deg[1] - pe_deg[0], se_deg[1] - se_deg[0]
    extent = (pe_deg[0] - step_pe / 2, pe_deg[-1] + step_pe / 2, se_deg[0] - step_se / 2, se_deg[-1] + step_se / 2)
    image = ax.imshow(strain.T, origin="lower", extent=extent, aspect="auto", cmap=CMAP, vmin=0.0,
                      vmax=vmax if vmax is not None else max(float(np.nanmax(strain)), 1e-6), interpolation="nearest")
    bar = fig.colorbar(image, ax=ax)
    bar.set_label("tendon strain (%)")
    if threshold is not None and np.nanmax(strain) > threshold > np.nanmin(strain):
        ax.contour(pe_deg, se_deg, strain.T, levels=[threshold], colors="white", linewidths=1.2)
        bar.ax.axhline(threshold, color="white", linewidth=1.2)
    if slack is not None and slack.any():
        ax.contourf(pe_deg, se_deg, slack.T.astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
    if mark is not None:
        ax.plot([mark[0]], [mark[1]], marker="o", markersize=9, markerfacecolor="none", markeredgecolor="red",
                markeredgewidth=2)
    ax.set_xlabel("plane of elevation (deg)")
    ax.set_ylabel("shoulder elevation (deg)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
