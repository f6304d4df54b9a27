"""The paper's figures for a probe-servo run (Krupa & Chaumette 2006, Figs. 3-8), as PNG."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_probe_plots"]


def write_probe_plots(folder: str | Path, records, sc, lines) -> list[Path]:
    """Figs 3/6 (image coordinates and theta u over iterations), 4/7 (image trajectories of P1,
    P2), 5/8 (estimated ^su and ^0u over iterations)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("--plots needs matplotlib: pip install 'usvs[bench]'") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    k = np.array([r.k for r in records])
    s = np.array([r.s_px for r in records])  # (K, n, 2)
    tu = np.array([r.theta_u_deg for r in records])
    out = []
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for i in range(s.shape[1]):
        a1.plot(k, s[:, i, 0], label=f"x{i + 1}")
        a1.plot(k, s[:, i, 1], label=f"y{i + 1}")
    a1.set_xlabel("iteration")
    a1.set_ylabel("image coordinates (px)")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(k, tu)
    a2.set_xlabel("iteration")
    a2.set_ylabel("|theta u| (deg)")
    a2.grid(alpha=0.3)
    fig.suptitle(f"{sc.name}: image coordinates of P1, P2 and theta-u error (paper Figs. 3/6)")
    fig.tight_layout()
    out.append(folder / "coordinates_theta_u.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    for i in range(s.shape[1]):
        ax.plot(s[:, i, 0], s[:, i, 1], label=f"P{i + 1}")
        ax.plot(s[0, i, 0], s[0, i, 1], "o", color=f"C{i}")
    ax.plot(*sc.target_px.T, "g+", ms=14, label="target")
    ax.set_xlim(0, 720)
    ax.set_ylim(576, 0)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"{sc.name}: image trajectories (paper Figs. 4/7)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.append(folder / "trajectories.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(2, len(lines), figsize=(5 * len(lines), 6), squeeze=False)
    us = np.array([r.u_s_hat for r in records])
    u0 = np.array([r.u0_hat for r in records])
    for i in range(len(lines)):
        for j, c in enumerate("xyz"):
            axes[0, i].plot(k, us[:, i, j], label=f"^su{i + 1} {c}")
            axes[1, i].plot(k, u0[:, i, j], label=f"^0u{i + 1} {c}")
            axes[1, i].axhline(lines[i].direction[j], color=f"C{j}", ls=":", lw=0.8)
        axes[0, i].set_title(f"line {i + 1}: estimated ^su (probe frame)")
        axes[1, i].set_title(f"line {i + 1}: estimated ^0u (base frame; dotted: truth)")
        for a in axes[:, i]:
            a.legend(fontsize=7)
            a.grid(alpha=0.3)
            a.set_xlabel("iteration")
    fig.suptitle(f"{sc.name}: estimated line directions (paper Figs. 5/8)")
    fig.tight_layout()
    out.append(folder / "line_directions.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    return out
