"""``usvs sweep report``: what a results table says, as pictures and a Markdown table.

- ``convergence_domain.png``: per swept numeric parameter (a perturbation, a calibration error, a
  gain, ...), the success rate (converged runs over runs, error rows included) over the parameter's
  magnitude in :data:`BINS` bins, one line per group, with the number of runs written at each bin;
- ``error_distributions.png``: the cumulative distribution of each group's main figure
  (:data:`MAIN_FIGURE`: the true crossings' final error of a probe run, the instrument's error band,
  the calibration's reconstruction error, the tracker's RMSE);
- ``report.md`` and ``report.json``: per group the outcomes, the success rate, the main figure's
  median, 95th percentile and maximum, the mean run time, and the binned success rates.

A group is a study, split by its categorical parameters that take several values (``features``).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from usvs.pipeline.io.jsonout import json_text
from usvs.pipeline.sweep.engine import ROW_COLUMNS

__all__ = ["write_report", "summarize", "MAIN_FIGURE", "BINS"]

BINS = 6
MAIN_FIGURE = {"probe": ("result.final_true_error_px", "px"), "instrument": ("result.band.mm", "mm"),
               "calibration": ("result.reconstruction_error_mm", "mm"), "track": ("result.usvs.rmse_px", "px")}
_CONVERGING_TASKS = ("probe", "instrument", "calibration")


def _parameters(rows: list[dict]) -> list[str]:
    return sorted({k for r in rows for k in r if k not in ROW_COLUMNS and not k.startswith("result.")})


def _varying(rows: list[dict], name: str) -> list:
    return sorted({r.get(name) for r in rows if r.get(name) is not None}, key=str)


def _groups(rows: list[dict]) -> dict[str, list[dict]]:
    """Rows by study and by the values of its varying categorical parameters."""
    out: dict[str, list[dict]] = {}
    for study in sorted({r["study"] for r in rows}):
        sel = [r for r in rows if r["study"] == study]
        cats = [p for p in _parameters(sel) if len(_varying(sel, p)) > 1
                and all(isinstance(v, (str, bool)) for v in _varying(sel, p))]
        for r in sel:
            label = ", ".join([study] + [f"{c}={r.get(c)}" for c in cats])
            out.setdefault(label, []).append(r)
    return out


def _numeric_axes(rows: list[dict]) -> list[str]:
    """Swept numeric parameters: numbers (not bools) taking more than two values."""
    return [p for p in _parameters(rows) if len(_varying(rows, p)) > 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in _varying(rows, p))]


def _bins(rows: list[dict], axis: str, edges: np.ndarray) -> list[dict]:
    """Runs and success rate per bin of ``|axis|`` (the last bin closed)."""
    mags = np.array([abs(r[axis]) if r.get(axis) is not None else np.nan for r in rows], dtype=np.float64)
    outcome = np.array([r["outcome"] for r in rows])
    out = []
    for i in range(len(edges) - 1):
        last = i == len(edges) - 2
        sel = (mags >= edges[i]) & ((mags <= edges[i + 1]) if last else (mags < edges[i + 1]))
        n = int(sel.sum())
        kinds, counts = np.unique(outcome[sel], return_counts=True)
        out.append({"from": float(edges[i]), "to": float(edges[i + 1]), "runs": n,
                    "success_rate": float(np.mean(outcome[sel] == "converged")) if n else None,
                    "outcomes": {str(k): int(c) for k, c in zip(kinds, counts)}})
    return out


def _figure_stats(rows: list[dict], task: str) -> dict:
    name, unit = MAIN_FIGURE[task]
    v = np.array([r[name] for r in rows if isinstance(r.get(name), (int, float))], dtype=np.float64)
    v = v[np.isfinite(v)]
    stats = {"figure": name, "unit": unit, "runs_with_figure": int(v.size)}
    if v.size:
        stats |= {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}
    return stats


def summarize(rows: list[dict]) -> dict:
    """Per group: outcomes, success rate, the main figure's statistics, the binned success rates."""
    groups = {}
    for label, sel in _groups(rows).items():
        task = sel[0]["task"]
        outcomes = {o: sum(r["outcome"] == o for r in sel) for o in sorted({r["outcome"] for r in sel})}
        times = [r["run_s"] for r in sel if isinstance(r.get("run_s"), (int, float))]
        g = {"task": task, "runs": len(sel), "outcomes": outcomes,
             "success_rate": outcomes.get("converged", 0) / len(sel) if task in _CONVERGING_TASKS else None,
             "main_figure": _figure_stats(sel, task), "mean_run_s": float(np.mean(times)) if times else None,
             "domain": {}}
        if task in _CONVERGING_TASKS:
            for axis in _numeric_axes(sel):
                top = max(abs(r[axis]) for r in sel if r.get(axis) is not None)
                g["domain"][axis] = _bins(sel, axis, np.linspace(0.0, top if top > 0 else 1.0, BINS + 1))
        groups[label] = g
    return {"runs": len(rows), "groups": groups}


def write_report(rows: list[dict], folder: str | Path) -> dict:
    """The pictures, ``report.md`` and ``report.json`` of ``rows`` into ``folder``; returns the
    summary (:func:`summarize`) with the files written."""
    if not rows:
        raise ValueError("the results table has no rows")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("sweep report needs matplotlib: pip install 'usvs[bench]'") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    res = summarize(rows)
    files = [folder / "report.md", folder / "report.json"]
    if any(g["domain"] for g in res["groups"].values()):
        files.append(_plot_domain(plt, folder / "convergence_domain.png", res))
    files.append(_plot_errors(plt, folder / "error_distributions.png", rows))
    files[0].write_text(markdown(res))
    res["files"] = [str(f) for f in files]
    files[1].write_text(json_text(res, indent=1))
    return res


def _plot_domain(plt, path: Path, res: dict) -> Path:
    """Success rate over each axis's magnitude, one line per group, run counts at the points."""
    axes_names = sorted({a for g in res["groups"].values() for a in g["domain"]})
    fig, axs = plt.subplots(1, len(axes_names), figsize=(5.2 * len(axes_names), 4.2), squeeze=False)
    for ax, name in zip(axs[0], axes_names):
        for label, g in res["groups"].items():
            bins = g["domain"].get(name)
            if not bins:
                continue
            x = [0.5 * (b["from"] + b["to"]) for b in bins if b["runs"]]
            y = [b["success_rate"] for b in bins if b["runs"]]
            line, = ax.plot(x, y, "o-", label=label)
            for xi, yi, b in zip(x, y, [b for b in bins if b["runs"]]):
                ax.annotate(str(b["runs"]), (xi, yi), textcoords="offset points", xytext=(0, 5), fontsize=7,
                            ha="center", color=line.get_color())
        ax.set_ylim(-0.05, 1.12)
        _label(ax, f"|{name}|", "converged / runs (numbers: runs per bin)")
    return _save(plt, fig, "convergence domain", path)


def _plot_errors(plt, path: Path, rows: list[dict]) -> Path:
    """Cumulative distribution of each group's main figure (log scale where all are positive)."""
    groups = _groups(rows)
    tasks = sorted({g[0]["task"] for g in groups.values()})
    fig, axs = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4.0), squeeze=False)
    for ax, task in zip(axs[0], tasks):
        name, unit = MAIN_FIGURE[task]
        logx = True
        for label, sel in groups.items():
            if sel[0]["task"] != task:
                continue
            v = np.sort([r[name] for r in sel if isinstance(r.get(name), (int, float)) and math.isfinite(r[name])])
            if v.size:
                ax.step(v, np.arange(1, v.size + 1) / len(sel), where="post", label=f"{label} ({v.size} of {len(sel)})")
                logx &= bool(v[0] > 0)
        if logx:
            ax.set_xscale("log")
        _label(ax, f"{name} ({unit})", "fraction of runs")
    return _save(plt, fig, "error distributions", path)


def _label(ax, xlabel: str, ylabel: str):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _save(plt, fig, title: str, path: Path) -> Path:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _num(v, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def markdown(res: dict) -> str:
    """The summary as Markdown: one table of the groups, one per group of its binned success rates."""
    lines = [f"# Sweep report ({res['runs']} runs)", "",
             "| group | runs | outcomes | success rate | main figure | median | p95 | max | mean run (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, g in res["groups"].items():
        f = g["main_figure"]
        outcomes = ", ".join(f"{k} {v}" for k, v in g["outcomes"].items())
        lines.append(f"| {label} | {g['runs']} | {outcomes} | {_num(g['success_rate'], '.2f')} | {f['figure']} "
                     f"({f['unit']}) | {_num(f.get('median'))} | {_num(f.get('p95'))} | {_num(f.get('max'))} | "
                     f"{_num(g['mean_run_s'], '.2f')} |")
    for label, g in res["groups"].items():
        for axis, bins in g["domain"].items():
            lines += ["", f"## {label}: success rate over |{axis}|", "", "| bin | runs | success rate | outcomes |",
                      "|---|---|---|---|"]
            lines += [f"| {b['from']:.3g} - {b['to']:.3g} | {b['runs']} | {_num(b['success_rate'], '.2f')} | "
                      + ", ".join(f"{k} {v}" for k, v in b["outcomes"].items()) + " |" for b in bins]
    return "\n".join(lines) + "\n"
