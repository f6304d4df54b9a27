"""The papers' figures as PNG: a probe-servo run (Krupa & Chaumette 2006, Figs. 3-8), an
instrument-servo run (Vitrani et al. 2007, Figs. 4, 5, 7), the P1 map, and a contact sheet
(``index.png``) of a run's figures.  Points are named P1, P2 (for the instrument: Vitrani et
al.'s M1, M2).  A run's figures are drawn from its bounded history
(:class:`~usvs.pipeline.io.history.ProbePlotHistory`, :class:`~usvs.pipeline.io.history.InstrumentPlotHistory`,
filled as the loop runs), or from its records."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from usvs.pipeline.io.history import InstrumentPlotHistory, ProbePlotHistory, probe_theta_u_rows

__all__ = ["write_probe_plots", "write_instrument_plots", "write_p1_map", "write_contact_sheet", "probe_theta_u_deg",
           "FULCRUM_BOUND_MM"]

DPI = 110
#: Vitrani et al.'s Fig. 7: the fulcrum error bound (mm) a run with integrated joints keeps to
FULCRUM_BOUND_MM = 0.25
CONTACT_COLUMNS = 2
#: the delta panel spans at least this (mm), so that a constant delta looks constant
MIN_DELTA_SPAN_MM = 1.0
_TRUE_STYLE = {"ls": ":", "lw": 1.2}


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("plots need matplotlib: pip install 'usvs[bench]'") from None
    return plt


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_contact_sheet(folder: str | Path, figures, name: str = "index.png") -> Path:
    """All of a run's figures on one page, each under its file name.

    Parameters
    ----------
    folder : str or pathlib.Path
    figures : sequence of path
        PNG files.
    name : str, optional
        The sheet's file name in ``folder``.

    Returns
    -------
    pathlib.Path
        ``folder/name``.

    Raises
    ------
    ValueError
        matplotlib is not installed.
    """
    plt = _pyplot()
    figures = [Path(f) for f in figures]
    rows = max(1, int(np.ceil(len(figures) / CONTACT_COLUMNS)))
    fig, axes = plt.subplots(rows, CONTACT_COLUMNS, figsize=(7 * CONTACT_COLUMNS, 5 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, f in zip(axes.ravel(), figures):
        ax.imshow(plt.imread(str(f)))
        ax.set_title(f.name, fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(folder) / name, plt)


# -- instrument ------------------------------------------------------------------------------------

def _instrument_title(summary) -> str:
    """Scenario and features; gain adaptation only for s2 (it acts on delta, eqs. 12-16); the fulcrum."""
    parts = [summary["features"]]
    if summary["features"] == "s2":
        parts.append(f"gain adaptation {'on' if summary['gain_adaptation'] else 'off'}")
    parts.append(f"fulcrum {summary['fulcrum']}")
    if summary.get("robot_integration_hz"):
        parts.append(f"joints integrated at {summary['robot_integration_hz']:g} Hz")
    return f"{summary['scenario']} ({', '.join(parts)})"


def _instrument_trajectories(folder: Path, name: str, h: InstrumentPlotHistory, summary, plt) -> Path:
    """Image trajectories of P1, P2 with the targets (Figs. 4, 5); on images the true echoes dotted."""
    series, cols = h.series, h.COLUMNS
    rows = series.samples()[1]
    M, true = rows[:, cols["M"]].reshape(-1, 2, 2), rows[:, cols["M_true"]].reshape(-1, 2, 2)
    first, last = series.first[cols["M"]].reshape(2, 2), series.last[cols["M"]].reshape(2, 2)
    tracked = summary["source"] == "images"
    fig, ax = plt.subplots(figsize=(6.4, 6))
    for i, c in enumerate(("tab:red", "tab:blue")):
        ax.plot(M[:, i, 0], M[:, i, 1], color=c, label=f"P{i + 1} (M{i + 1})" + (" tracked" if tracked else ""))
        ax.plot(first[i, 0], first[i, 1], "o", color=c)
        ax.plot(last[i, 0], last[i, 1], "x", color=c, ms=10)
        if np.isfinite(true[:, i]).any():
            ax.plot(true[:, i, 0], true[:, i, 1], color=c, label=f"P{i + 1} true echo", **_TRUE_STYLE)
    for j, (x, y) in enumerate(np.unique(np.array(list(h.targets)).reshape(-1, 2), axis=0)):
        ax.plot(x, y, "g+", ms=14, mew=2, label="targets" if j == 0 else None)
    ax.set_xlabel("x (mm, F_P)")
    ax.set_ylabel("y (mm, F_P)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{_instrument_title(summary)}\nimage trajectories (o start, x end)", fontsize=10)
    fig.tight_layout()
    return _save(fig, folder / f"{name}_trajectories.png", plt)


def _at_least_span(ax, values, span: float):
    """Widen ``ax``'s y range to at least ``span`` around the finite ``values``."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size and v.max() - v.min() < span:
        mid = 0.5 * (v.max() + v.min())
        ax.set_ylim(mid - span / 2, mid + span / 2)


def _instrument_errors(folder: Path, name: str, h: InstrumentPlotHistory, summary, plt) -> Path:
    """The feature errors (mm; theta in rad on its own axis), delta (mm) and the fulcrum error (mm)."""
    series, e0 = h.series, h.COLUMNS["error"].start
    s2 = summary["features"] == "s2"
    labels = ("x_Pbar", "delta", "y_Pbar") if s2 else ("x_P1", "x_P2", "y_P1", "y_P2")
    panels = 4 if s2 else 3
    fig, axes = plt.subplots(panels, 1, figsize=(8, 2.4 * panels + 1), sharex=True)
    for i, lab in enumerate(labels):
        t, err = series.envelope(e0 + i)
        axes[0].plot(t, err * 1e3, label=f"{lab} - {lab}*")
    axes[0].set_ylabel("error (mm)")
    axes[0].legend(fontsize=8, ncol=4)
    rest = list(axes[1:])
    if s2:
        ax = rest.pop(0)
        ax.plot(*series.envelope(e0 + 3), color="tab:purple", label="theta - theta*")
        ax.set_ylabel("error (rad)")
        ax.legend(fontsize=8)
    t, delta = series.envelope(h.COLUMNS["delta"])
    rest[0].plot(t, delta)
    rest[0].set_ylabel("delta (mm)")
    _at_least_span(rest[0], delta, MIN_DELTA_SPAN_MM)
    rest[1].plot(*series.envelope(h.COLUMNS["fulcrum"]), label="|eps_T|")
    if summary.get("robot_integration_hz"):  # Fig. 7: a drift off T is possible only with integrated joints
        rest[1].axhline(FULCRUM_BOUND_MM, color="gray", ls="--", lw=0.8, label=f"{FULCRUM_BOUND_MM} mm (Fig. 7)")
    rest[1].legend(fontsize=8)
    rest[1].set_ylabel("fulcrum error (mm)")
    axes[-1].set_xlabel("iteration")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)
    fig.suptitle(_instrument_title(summary), fontsize=11)
    fig.tight_layout()
    return _save(fig, folder / f"{name}_errors.png", plt)


def write_instrument_plots(folder: str | Path, records, summary) -> list[Path]:
    """Image trajectories of P1, P2 with the targets (Vitrani et al. Figs. 4, 5 style; on images the
    true echoes dotted beside the tracked points), the feature errors, delta and the fulcrum error
    over time (Fig. 7 style), and their contact sheet ``index.png``.

    Parameters
    ----------
    folder : str or pathlib.Path
        Created if absent.
    records : InstrumentPlotHistory or iterable of InstrumentStep
        The run's history, or its records.
    summary : dict
        The run's summary (``scenario``, ``features``, ``source``, ``fulcrum``, ...: titles).

    Returns
    -------
    list of pathlib.Path
        The PNG files, the contact sheet last.
    """
    plt = _pyplot()
    if not isinstance(records, InstrumentPlotHistory):
        records = _filled(InstrumentPlotHistory(), "log_instrument_step", records)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{summary['scenario']}_{summary['features']}"
    out = [_instrument_trajectories(folder, name, records, summary, plt),
           _instrument_errors(folder, name, records, summary, plt)]
    return out + [write_contact_sheet(folder, out)]


# -- P1 map ----------------------------------------------------------------------------------------

def write_p1_map(path: str | Path, res) -> Path:
    """The (alpha, beta) maps of P1 for s1 and s2: colour the P1 margin (the smallest real part of an
    eigenvalue of ``A`` over the cell's imaged (d, theta); P1 holds where it is > 0), white where
    no (d, theta) images both jaws, a dot where only some do, the failing configurations marked x.

    Parameters
    ----------
    path : str or pathlib.Path
        The PNG file.
    res : dict
        :func:`usvs.control.instrument.p1_grid`'s result.

    Returns
    -------
    pathlib.Path
    """
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    a, b = np.asarray(res["alpha_deg"]), np.asarray(res["beta_deg"])
    margins = {fs: np.array([[np.nan if v is None else v for v in row] for row in res[fs]["margin_map"]], dtype=np.float64)
               for fs in ("s1", "s2")}
    finite = np.concatenate([m[np.isfinite(m)] for m in margins.values()])
    vmin, vmax = (min(0.0, finite.min()), max(finite.max(), 1e-3)) if finite.size else (0.0, 1.0)
    cmap = plt.get_cmap("viridis").with_extremes(bad="white")
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), constrained_layout=True)
    for ax, fs in zip(axes, ("s1", "s2")):
        r, m = res[fs], margins[fs]
        mesh = ax.pcolormesh(_cell_edges(a), _cell_edges(b), np.ma.masked_invalid(m.T), cmap=cmap, vmin=vmin, vmax=vmax)
        handles = []
        if np.isnan(m).any():
            handles.append(Patch(facecolor="white", edgecolor="0.4", label="not imaged (no (d, theta) images both jaws)"))
        part = (np.array(r["imaged_map"]) > 0) & (np.array(r["imaged_map"]) < 1)
        if part.any():
            ia, ib = np.nonzero(part)
            ax.plot(a[ia], b[ib], ".", color="0.15", ms=3)
            handles.append(Line2D([], [], ls="", marker=".", color="0.15", label="only some (d, theta) imaged"))
        if r["fails"]:
            f = np.array(r["fails"])
            ax.plot(f[:, 0], f[:, 1], "rx", ms=5)
            handles.append(Line2D([], [], ls="", marker="x", color="r", label="P1 fails at some d"))
        margin = "" if r["margin_min"] is None else f", margin >= {r['margin_min']:.2f}"
        ax.set_title(f"{fs}: P1 holds at {r['holds']}/{r['configurations']} imaged{margin}", fontsize=10)
        ax.set_xlabel("alpha (deg)")
        ax.set_ylabel("beta (deg)")
        if handles:
            ax.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(handles),
                      frameon=False)
    fig.colorbar(mesh, ax=axes, label="P1 margin min Re eig(A), dimensionless (1: exact, <= 0: fails)")
    fig.suptitle(_p1_suptitle(res), fontsize=11)
    return _save(fig, path, plt)


def _p1_suptitle(res) -> str:
    ext = res.get("image_extent_mm")
    image = "whole plane" if ext is None else f"image {ext[1] - ext[0]:g} x {ext[3] - ext[2]:g} mm"
    return (f"Property P1 (Vitrani et al. 2007): d {res['depth_mm'][0]:g}-{res['depth_mm'][-1]:g} mm, "
            f"T {res['trocar_height_mm']:g} mm above the plane, phi {res['phi_deg']:g} deg, {image}")


def _cell_edges(centres: np.ndarray) -> np.ndarray:
    """The cell boundaries of a grid of (increasing) cell centres, for ``pcolormesh``."""
    if centres.size == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    mid = (centres[1:] + centres[:-1]) / 2
    return np.concatenate([[2 * centres[0] - mid[0]], mid, [2 * centres[-1] - mid[-1]]])


# -- probe -----------------------------------------------------------------------------------------

def probe_theta_u_deg(records, sc) -> tuple[np.ndarray, np.ndarray]:
    """theta-u of ``^{s*}R_s`` per record (:func:`~usvs.pipeline.io.history.probe_theta_u_rows`).

    Parameters
    ----------
    records : iterable of StepRecord
    sc : ProbeScenario
        Their scenario (the desired orientation per step).

    Returns
    -------
    est, true : ndarray, shape (n, 3)
        The controller's estimate (from its estimated pose, the assumed calibration) and the true
        one (NaN where the true pose is unknown), in deg.
    """
    rows = [probe_theta_u_rows(r, sc) for r in records]
    return np.array([e for e, _ in rows]), np.array([t for _, t in rows])


def _filled(history, method: str, records):
    """``history`` fed every record (its sink ``method``)."""
    for r in records:
        getattr(history, method)(r)
    return history


def _probe_coordinates(folder: Path, h: ProbePlotHistory, sc, plt) -> Path:
    """Figs. 3/6: the image coordinates of P1, P2 (px) and theta-u's components (deg), the
    controller's estimate solid and the true one dotted."""
    series, s0 = h.series, h.columns("s_px").start
    est, true = h.columns("theta_u"), h.columns("theta_u_true")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.4))
    for i in range(h.n):
        a1.plot(*series.envelope(s0 + 2 * i), label=f"P{i + 1} x")
        a1.plot(*series.envelope(s0 + 2 * i + 1), label=f"P{i + 1} y")
    a1.set_ylabel("image coordinates (px)")
    for j, c in enumerate("xyz"):
        a2.plot(*series.envelope(est.start + j), color=f"C{j}", label=f"(theta u)_{c} estimated")
        k, tj = series.envelope(true.start + j)
        if np.isfinite(tj).any():
            a2.plot(k, tj, color=f"C{j}", label=f"(theta u)_{c} true", **_TRUE_STYLE)
    a2.set_ylabel("theta u (deg)")
    a2.set_title(f"final |theta u|: estimated {np.linalg.norm(series.last[est]):.2f} deg (assumed calibration), "
                 f"true {np.linalg.norm(series.last[true]):.2f} deg", fontsize=9)
    for ax in (a1, a2):
        ax.set_xlabel("iteration")
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{sc.name}: image coordinates of P1, P2 and theta-u (paper Figs. 3/6)")
    fig.tight_layout()
    return _save(fig, folder / "coordinates_theta_u.png", plt)


def _probe_trajectories(folder: Path, h: ProbePlotHistory, sc, plt) -> Path:
    """Figs. 4/7: the image trajectories of P1, P2 to the target."""
    cols = h.columns("s_px")
    s = h.series.samples()[1][:, cols].reshape(-1, h.n, 2)
    first = h.series.first[cols].reshape(h.n, 2)
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    for i in range(h.n):
        ax.plot(s[:, i, 0], s[:, i, 1], label=f"P{i + 1}")
        ax.plot(first[i, 0], first[i, 1], "o", color=f"C{i}")
    ax.plot(*sc.target_px.T, "g+", ms=14, label="target")
    ax.set_xlim(0, 720)
    ax.set_ylim(576, 0)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"{sc.name}: image trajectories (paper Figs. 4/7; o start)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, folder / "trajectories.png", plt)


def _probe_directions(folder: Path, h: ProbePlotHistory, sc, lines, plt) -> Path:
    """Figs. 5/8: the estimated directions ^su and ^0u; the true ^0u dotted, with the estimate's
    sign (a line's direction has no sign)."""
    series, us, u0 = h.series, h.columns("u_s").start, h.columns("u0")
    u0_last = series.last[u0].reshape(h.n, 3)
    fig, axes = plt.subplots(2, len(lines), figsize=(5 * len(lines), 6.5), squeeze=False)
    for i in range(len(lines)):
        truth = np.asarray(lines[i].direction, dtype=np.float64)
        truth = truth * (1.0 if truth @ u0_last[i] >= 0 else -1.0)
        for j, c in enumerate("xyz"):
            axes[0, i].plot(*series.envelope(us + 3 * i + j), label=f"^su{i + 1} {c}")
            axes[1, i].plot(*series.envelope(u0.start + 3 * i + j), color=f"C{j}", label=f"^0u{i + 1} {c}")
            axes[1, i].axhline(truth[j], color=f"C{j}", **_TRUE_STYLE)
        axes[0, i].set_title(f"string {i + 1}: estimated ^su (probe frame)", fontsize=10)
        axes[1, i].set_title(f"string {i + 1}: estimated ^0u (base frame; dotted: truth)", fontsize=10)
        for a in axes[:, i]:
            a.set_ylabel("direction (unit vector)")
            a.legend(fontsize=7)
            a.grid(alpha=0.3)
            a.set_xlabel("iteration")
    fig.suptitle(f"{sc.name}: estimated line directions (paper Figs. 5/8)")
    fig.tight_layout()
    return _save(fig, folder / "line_directions.png", plt)


def write_probe_plots(folder: str | Path, records, sc, lines) -> list[Path]:
    """Krupa & Chaumette Figs. 3/6 (image coordinates and theta-u, estimated and true, over
    iterations), 4/7 (image trajectories of P1, P2), 5/8 (estimated ^su and ^0u over iterations),
    and their contact sheet ``index.png``.

    Parameters
    ----------
    folder : str or pathlib.Path
        Created if absent.
    records : ProbePlotHistory or iterable of StepRecord
        The run's history, or its records.
    sc : ProbeScenario
        The run's scenario.
    lines : sequence of Line
        The scene's strings (their true directions ^0u are drawn).

    Returns
    -------
    list of pathlib.Path
        The PNG files, the contact sheet last.
    """
    plt = _pyplot()
    if not isinstance(records, ProbePlotHistory):
        records = list(records)
        records = _filled(ProbePlotHistory(sc, len(records[0].s_px)), "log_probe_step", records)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = [_probe_coordinates(folder, records, sc, plt), _probe_trajectories(folder, records, sc, plt),
           _probe_directions(folder, records, sc, lines, plt)]
    return out + [write_contact_sheet(folder, out)]
