"""The papers' figures as PNG: a probe-servo run (Krupa & Chaumette 2006, Figs. 3-8), an
instrument-servo run (Vitrani et al. 2007, Figs. 4, 5, 7) and the P1 map."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_probe_plots", "write_instrument_plots", "write_p1_map"]


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("plots need matplotlib: pip install 'usvs[bench]'") from None
    return plt


def write_instrument_plots(folder: str | Path, records, summary) -> list[Path]:
    """Image trajectories of M1, M2 with the targets (Figs. 4, 5 style; on images the true echoes
    dotted beside the tracked points), the feature errors and delta over time, and the fulcrum
    error over time (Fig. 7 style)."""
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{summary['scenario']}_{summary['features']}"
    M = np.array([r.M[:, :2] * 1e3 if r.M is not None else np.full((2, 2), np.nan) for r in records])
    tgt = np.array([[[r.target_s1[0], r.target_s1[2]], [r.target_s1[1], r.target_s1[3]]] for r in records]) * 1e3
    t = np.array([r.k for r in records])
    out = []
    fig, ax = plt.subplots(figsize=(6, 6))
    true = np.array([r.M_true[:, :2] * 1e3 if r.M_true is not None else np.full((2, 2), np.nan) for r in records])
    tracked = summary["source"] == "images"
    for i, c in enumerate(("tab:red", "tab:blue")):
        ax.plot(M[:, i, 0], M[:, i, 1], color=c, label=f"M{i + 1}" + (" tracked" if tracked else ""))
        ax.plot(M[0, i, 0], M[0, i, 1], "o", color=c)
        ax.plot(M[-1, i, 0], M[-1, i, 1], "x", color=c, ms=10)
        if np.isfinite(true[:, i]).any():  # on images: where the jaws' echoes really were
            ax.plot(true[:, i, 0], true[:, i, 1], color=c, ls=":", lw=1.0, label=f"M{i + 1} true echo")
    for j, (x, y) in enumerate(np.unique(np.round(tgt.reshape(-1, 2), 6), axis=0)):
        ax.plot(x, y, "g+", ms=14, mew=2, label="targets" if j == 0 else None)
    ax.set_xlabel("x (mm, F_P)")
    ax.set_ylabel("y (mm, F_P)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"{summary['scenario']} with {summary['features']}: image trajectories (o start, x end)")
    fig.tight_layout()
    out.append(folder / f"{name}_trajectories.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    err = np.array([r.error for r in records])
    labels = ("x_M1", "x_M2", "y_M1", "y_M2") if summary["features"] == "s1" else ("x_Mbar", "delta", "y_Mbar", "theta (rad)")
    for i, lab in enumerate(labels):
        a1.plot(t, err[:, i] * (1.0 if "rad" in lab else 1e3), label=lab)
    a1.set_ylabel("error s - s* (mm, rad)")
    a1.legend(fontsize=8, ncol=4)
    a1.grid(alpha=0.3)
    a2.plot(t, [r.delta * 1e3 for r in records])
    a2.set_ylabel("delta (mm)")
    a2.grid(alpha=0.3)
    a3.plot(t, [r.fulcrum_error_m * 1e3 for r in records])
    a3.axhline(0.25, color="gray", ls="--", lw=0.8)
    a3.set_ylabel("fulcrum error (mm)")
    a3.set_xlabel("iteration")
    a3.grid(alpha=0.3)
    fig.suptitle(f"{summary['scenario']} ({summary['features']}, gain adaptation "
                 f"{'on' if summary['gain_adaptation'] else 'off'}, fulcrum {summary['fulcrum']})")
    fig.tight_layout()
    out.append(folder / f"{name}_errors.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    return out


def write_p1_map(path: str | Path, res) -> Path:
    """The (alpha, beta) maps of the fraction of configurations where P1 holds, s1 and s2."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, fs in zip(axes, ("s1", "s2")):
        m = np.array([[np.nan if v is None else v for v in row] for row in res[fs]["map"]], dtype=np.float64)
        a, b = res["alpha_deg"], res["beta_deg"]
        im = ax.imshow(m.T, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="RdYlGn",
                       extent=[a[0], a[-1], b[0], b[-1]])
        ax.set_xlabel("alpha (deg)")
        ax.set_ylabel("beta (deg)")
        ax.set_title(f"P1 with {fs}: {res[fs]['holds']}/{res[fs]['configurations']} hold (white: jaws not imaged)")
    fig.colorbar(im, ax=axes, label="fraction of (d, theta) where P1 holds")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_probe_plots(folder: str | Path, records, sc, lines) -> list[Path]:
    """Figs 3/6 (image coordinates and theta u over iterations), 4/7 (image trajectories of P1,
    P2), 5/8 (estimated ^su and ^0u over iterations)."""
    plt = _pyplot()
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
