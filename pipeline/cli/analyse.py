"""``usvs analyse p1``: property P1 of Vitrani et al. 2007 over a grid of configurations."""
from __future__ import annotations

import numpy as np

from usvs.pipeline.cli.common import add_output_options, print_result, show_help

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    p = subparsers.add_parser("analyse", help="analyses of the control laws",
                              description="Analyses of the control laws over configuration grids.")
    p.set_defaults(command_parser=p)
    analyses = p.add_subparsers(dest="analysis", metavar="WHAT")
    q = analyses.add_parser("p1", help="property P1 of Vitrani et al.: where A = J_s J_s_hat^-1 is regular with "
                                       "positive eigenvalues",
                            description="Property P1 (Vitrani et al. 2007, section III-B and appendix): det A != 0 "
                                        "and all eigenvalues of A = J_s (R_i J_i(pi,0))^-1 positive, A computed with "
                                        "the exact image Jacobian, over a grid of (alpha, beta), depths and image "
                                        "orientations, for s1 and s2.")
    q.add_argument("--alpha-deg", default="100:260:5", metavar="LO:HI:STEP", help="alpha grid (default 100:260:5)")
    q.add_argument("--beta-deg", default="-60:60:5", metavar="LO:HI:STEP", help="beta grid (default -60:60:5)")
    q.add_argument("--depth-mm", default="20,30,40", help="depths d (default 20,30,40)")
    q.add_argument("--trocar-height-mm", type=float, default=40.0, help="T above the image plane (default 40)")
    q.add_argument("--phi-deg", type=float, default=15.0, help="jaw half opening (default 15)")
    q.add_argument("--image-mm", default=None, metavar="WIDTH,HEIGHT",
                   help="the image the jaws must cross the plane in, centred on the probe frame's origin (mm; "
                        "default: the instrument render scene's, 108,86.4; 'none': the whole plane)")
    q.add_argument("--plot", default=None, metavar="PNG",
                   help="write the (alpha, beta) map of P1's margin as PNG (white: not imaged)")
    add_output_options(q, progress=False)


def run(args) -> int:
    if args.analysis != "p1":
        show_help(args.command_parser)
    from usvs.control.instrument import p1_grid

    from usvs.pipeline.io.paths import check_outputs

    check_outputs(files={"--plot": args.plot})
    grids = _grid(args.alpha_deg, "--alpha-deg"), _grid(args.beta_deg, "--beta-deg"), _grid(args.depth_mm, "--depth-mm")
    if np.prod([g.size for g in grids]) > MAX_CONFIGURATIONS:
        raise ValueError(f"--alpha-deg x --beta-deg x --depth-mm: {' x '.join(str(g.size) for g in grids)} "
                         f"configurations, more than {MAX_CONFIGURATIONS}")
    res = p1_grid(grids[0], grids[1], grids[2] * 1e-3, args.trocar_height_mm * 1e-3, np.radians(args.phi_deg),
                  image_extent_m=_image_extent_m(args.image_mm))
    if args.plot:
        from usvs.pipeline.io.plots import write_p1_map

        res["plot"] = str(write_p1_map(args.plot, res))
    return print_result(res, args.json, _summary)


#: values one grid axis may have (the default grids have < 100)
MAX_GRID_VALUES = 10_000
#: configurations of the whole grid (the default one has ~5000)
MAX_CONFIGURATIONS = 1_000_000


def _grid(text: str, name: str) -> np.ndarray:
    """``LO:HI:STEP`` (HI included) or a comma list of numbers, as an array."""
    try:
        if ":" in text:
            lo, hi, step = (float(v) for v in text.split(":"))
            if not (step > 0 and hi >= lo and np.isfinite(lo + hi + step)):
                raise ValueError
            count = (hi - lo) / step + 1
            if not count <= MAX_GRID_VALUES:  # inf too (a huge range over a tiny step)
                raise ValueError(f"{name} {text}: {count:.4g} values, more than {MAX_GRID_VALUES}")
            return np.arange(lo, hi + 0.5 * step, step)
        values = np.array([float(v) for v in text.split(",")])
        if not np.all(np.isfinite(values)) or values.size > MAX_GRID_VALUES:
            raise ValueError
        return values
    except ValueError as exc:
        if str(exc).startswith(name):
            raise
        raise ValueError(f"{name}: expected LO:HI:STEP or a comma list of numbers, got {text!r}") from None


#: the render scene whose probe image is ``--image-mm``'s default (the instrument scenarios' images)
IMAGE_SCENE = "instrument"


def _image_extent_m(text: str | None):
    """``--image-mm``: ``(x_min, x_max, y_min, y_max)`` of the image in the probe frame (m), or None
    for the whole plane; by default the :data:`IMAGE_SCENE` render scene's probe image."""
    if text is None:
        from usvs.render import load_scenario

        p = load_scenario(IMAGE_SCENE).probe
        (cx, cy), (sx, sy) = p.center_px, p.pixel_size_m
        return -cx * sx, (p.width_px - cx) * sx, -cy * sy, (p.height_px - cy) * sy
    if text.strip().lower() == "none":
        return None
    try:
        w, h = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--image-mm: expected WIDTH,HEIGHT in mm or 'none', got {text!r}") from None
    if not (w > 0 and h > 0 and np.isfinite(w + h)):
        raise ValueError(f"--image-mm: width and height must be positive finite mm, got {text!r}")
    return -w / 2e3, w / 2e3, -h / 2e3, h / 2e3


def _summary(res: dict) -> str:
    lines = []
    ext = res["image_extent_mm"]
    where = "anywhere" if ext is None else f"in the {ext[1] - ext[0]:g} x {ext[3] - ext[2]:g} mm image"
    for fs in ("s1", "s2"):
        r = res[fs]
        lines.append(f"P1 with {fs}: holds at {r['holds']} of {r['configurations']} configurations where both jaws "
                     f"cross the plane {where} ({r['not_imaged']} more do not image both); fails at {len(r['fails'])}"
                     + (f", e.g. alpha, beta = {r['fails'][0][:2]} deg" if r["fails"] else "")
                     + f"; eigenvalues real at {r['real']}"
                     + ("" if r["margin_min"] is None else f"; margin (min Re eig A) >= {r['margin_min']:.3f}"))
    return "\n".join(lines)
