"""The paper-style qualitative figure of a scan (matplotlib): per level, the partial
(red), completed (blue) and true (green) points from behind and from the side. The
interactive 3D view is :class:`envs.render.spine_view.SpineView`.

World frame (DESIGN.md), metres.
"""

from __future__ import annotations

import numpy as np

from envs.core.io import save_figure
from envs.core.labels import LUMBAR


def qualitative_figure(path, partial: dict, completion: dict, truth: dict,
                       title: str = "") -> None:
    """Write a PNG in the paper's style: per level, partial (red), completion (blue)
    and truth (green), posterior and lateral views (mm, world axes).

    Args:
        partial, completion, truth: level -> (N, 3) world metres (missing levels
            are drawn empty).
    """
    import matplotlib  # optional: matplotlib, only for this figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [lv for lv in LUMBAR
              if lv in completion or lv in truth or lv in partial]
    if not levels:
        raise ValueError("no level to draw")
    fig, axes = plt.subplots(2, len(levels), figsize=(2.6 * len(levels), 5.2), squeeze=False)
    for j, lv in enumerate(levels):
        for i, (a, b, name) in enumerate(((0, 1, "posterior (x, y)"), (1, 2, "lateral (y, z)"))):
            ax = axes[i, j]
            for cloud, color, size in ((truth.get(lv), "tab:green", 1.0),
                                       (completion.get(lv), "tab:blue", 1.0),
                                       (partial.get(lv), "tab:red", 1.5)):
                if cloud is not None and len(cloud):
                    c = 1e3 * np.asarray(cloud)
                    ax.scatter(c[:, a], c[:, b], s=size, c=color, linewidths=0)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(lv)
            if j == 0:
                ax.set_ylabel(name, fontsize=7)
    fig.suptitle(title + "  (red partial, blue completion, green truth; mm)", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
