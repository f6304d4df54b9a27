"""The pictures of ``usvs bench real --report DIR`` (matplotlib, Agg): a frame with both point sets,
and the differences over the frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_frame", "plot_errors"]

#: the zoomed panel spans this many px around the most differing dot
_ZOOM_HALF_PX = 30
#: PNG resolution (dots per inch)
_DPI = 110


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ValueError("bench real --report needs matplotlib: pip install 'usvs[bench]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_frame(recording: str, tracks, seg, out: dict, path: Path) -> None:
    """The frame where usvs and PLUS differ most (else frame 0): the whole frame with PLUS's dots
    (x) and the tracked points (+, numbered), and a zoom on the most differing dot."""
    from usvs.pipeline.io.plus import read_plus_sequence

    plt = _pyplot()
    est = tracks[0]
    worst = out["differ"][0] if out["differ"] else None
    k = worst["frame"] if worst else min(seg.points)
    img = read_plus_sequence(recording).image(k)
    theirs, ours = seg.points[k], est[k]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.5, 1]})
    for ax in axes:
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        ax.plot(theirs[:, 0], theirs[:, 1], "x", color="tab:orange", ms=9, mew=1.8, label="PLUS fCal SegmentedPoints")
        ax.plot(ours[:, 0], ours[:, 1], "+", color="tab:cyan", ms=11, mew=1.5, label="usvs tracked")
    for i, (x, y) in enumerate(ours):
        if np.isfinite(x):
            axes[0].annotate(f"P{i + 1}", (x, y), xytext=(6, -6), textcoords="offset points", color="tab:cyan",
                             fontsize=8)
    axes[0].set_title(f"frame {k}")
    axes[0].legend(loc="lower right", fontsize=8)
    if worst:
        cx, cy = ours[worst["point"]]
        axes[1].set_xlim(cx - _ZOOM_HALF_PX, cx + _ZOOM_HALF_PX)
        axes[1].set_ylim(cy + _ZOOM_HALF_PX, cy - _ZOOM_HALF_PX)
        axes[1].set_title(f"wire {worst['wire']}: usvs - PLUS = ({worst['dx_px']}, {worst['dy_px']}) px")
    axes[1].set_xlabel("x (px)")
    axes[0].set_ylabel("y (px)")
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


def plot_errors(tracks, seg, path: Path) -> None:
    """Per wire: the tracked point's distance to PLUS's dot over the frames (top) and the
    differences (dx, dy) px (bottom: a wire's cloud off the origin is a bias)."""
    from usvs.pipeline.bench.real import _match

    plt = _pyplot()
    est = tracks[0]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 8))
    series = {j: ([], [], []) for j in range(len(seg.wires))}
    for k in sorted(seg.points):
        if k in est:
            for i, j, dist in _match(est[k], seg.points[k]):
                dx, dy = est[k][i] - seg.points[k][j]
                series[j][0].append(k)
                series[j][1].append(dist)
                series[j][2].append((dx, dy))
    for j, (frames, dists, d) in series.items():
        top.plot(frames, dists, ".-", ms=3, lw=0.7, label=seg.wires[j])
        if d:
            v = np.array(d)
            bottom.plot(v[:, 0], v[:, 1], ".", ms=3, label=seg.wires[j])
    for k in seg.failed:
        top.axvspan(k - 0.5, k + 0.5, color="0.85", lw=0)
    top.set_xlabel("frame (grey: PLUS failed to segment)")
    top.set_ylabel("|usvs - PLUS| (px)")
    top.legend(fontsize=7, ncol=5)
    bottom.axhline(0, color="0.5", lw=0.5)
    bottom.axvline(0, color="0.5", lw=0.5)
    bottom.set_xlabel("usvs - PLUS, x (px)")
    bottom.set_ylabel("usvs - PLUS, y (px)")
    bottom.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
