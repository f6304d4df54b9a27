"""N-wire calibration of a tracked recording (PLUS fCal's method, with a robust solve).

Per frame: the dots (:func:`~usvs.pipeline.calib.nwire.find_dots`), one line of three per N
(:func:`~usvs.pipeline.calib.nwire.find_lines`), each middle wire's point in the phantom frame
from the dots' ratio, carried to the probe frame by

    PhantomToProbe = (ProbeToTracker)^-1 . ReferenceToTracker . PhantomToReference

(the first two per frame from the recording, the last from the device-set file).  Which image line
is which N, and which end of a line is its first wire, is chosen once for the recording: the
labelling whose linear solve fits best (a probe does not flip during a recording).  Then
:func:`usvs.control.calibration.solve_image_to_probe` (robust, outlier frames rejected) and the
3-D reprojection errors as fCal computes them.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from usvs.control.calibration import (linear_image_to_probe, reprojection_errors_mm, solve_image_to_probe,
                                      trimmed_error_stats)
from usvs.pipeline.calib.nwire import MERGE_PX, PatternConfig, find_dots, find_lines, middle_alpha, pattern_config_for

__all__ = ["FrameLines", "segment_recording", "approximate_pixel_size_mm", "calibrate_nwire", "MIN_FRAMES", "TRANSFORMS"]

#: fewer usable frames than this do not calibrate (PlusLib: MIN_NUMBER_OF_VALID_CALIBRATION_FRAMES)
MIN_FRAMES = 10
#: the per-frame transforms a recording must carry
TRANSFORMS = ("ProbeToTracker", "ReferenceToTracker")


@dataclass(frozen=True)
class FrameLines:
    """One frame's segmentation.

    Attributes
    ----------
    index : int
        The frame's index in the recording.
    lines : ndarray, shape (n_nwires, 3, 2), or None
        The dots (px) of each N's line, or None.
    reason : str
        ``ok``, or why there are no lines.
    phantom_to_probe : ndarray, shape (4, 4), or None
        PhantomToProbe (mm) at the frame.
    """

    index: int
    lines: np.ndarray | None
    reason: str
    phantom_to_probe: np.ndarray | None


def _phantom_to_probe(seq, k: int, phantom_to_reference: np.ndarray):
    """PhantomToProbe (4x4) at frame k, or None and the reason."""
    mats = {}
    for name in TRANSFORMS:
        if not seq.transform_ok(name, k):
            return None, f"{name}Transform status not OK"
        mats[name] = seq.transform(name, k)
    return np.linalg.inv(mats["ProbeToTracker"]) @ mats["ReferenceToTracker"] @ phantom_to_reference, ""


def approximate_pixel_size_mm(seq, phantom) -> float:
    """The frames' pixel size for the pattern step's tolerances: the recording's ``ElementSpacing``
    when it is not PLUS's placeholder ``1 1``, else the device set's
    ``ApproximateSpacingMmPerPixel``, else fCal 2.0's.

    Parameters
    ----------
    seq : PlusSequence
    phantom : NWirePhantom

    Returns
    -------
    float
        (mm/px).
    """
    sx, sy = seq.spacing_mm
    if (sx, sy) != (1.0, 1.0) and sx > 0 and sy > 0:
        return float(np.sqrt(sx * sy))
    return phantom.approximate_spacing_mm or PatternConfig.pixel_size_mm


def segment_recording(seq, phantom, progress=None) -> list[FrameLines]:
    """The segmentation of every frame of a recording.

    Parameters
    ----------
    seq : PlusSequence
        With ``ProbeToTracker`` and ``ReferenceToTracker`` per frame (mm).
    phantom : NWirePhantom
    progress : tqdm, optional
        Advanced per frame.

    Returns
    -------
    list of FrameLines

    Raises
    ------
    ValueError
        Naming the file if a transform the solve needs is absent.
    """
    names = seq.transform_names
    missing = [n for n in TRANSFORMS if n not in names]
    if missing:
        raise ValueError(f"{seq.path}: no {', '.join(m + 'Transform' for m in missing)} field (has "
                         f"{', '.join(n + 'Transform' for n in names) or 'no transforms'}); an N-wire calibration "
                         "needs the probe's and the reference's poses per frame")
    pixel_mm = approximate_pixel_size_mm(seq, phantom)
    cfg = pattern_config_for(phantom, pixel_mm)
    merge_px = MERGE_PX * PatternConfig.pixel_size_mm / pixel_mm
    seps = [nw.outer_separation_mm for nw in phantom.nwires]
    out = []
    for k in range(len(seq)):
        if progress is not None:
            progress.update(1)
        if not seq.image_ok(k):
            out.append(FrameLines(k, None, "image status not OK", None))
            continue
        T, why = _phantom_to_probe(seq, k, phantom.phantom_to_reference)
        if T is None:
            out.append(FrameLines(k, None, why, None))
            continue
        lines, why = find_lines(find_dots(_as_uint8(seq.image(k)), merge_px=merge_px), seps, cfg)
        out.append(FrameLines(k, lines, why, T))
    return out


def _as_uint8(image: np.ndarray) -> np.ndarray:
    """An 8-bit frame as is; a 16-bit (or signed) one scaled by its maximum to 0-255."""
    if image.dtype == np.uint8:
        return image
    top = float(image.max())
    return (np.clip(image, 0, None) * (255.0 / top if top > 0 else 0.0)).astype(np.uint8)


def _labellings(n: int):
    """Every (order of the image lines for N 1..n, first-wire end flipped)."""
    return [(perm, flip) for perm in itertools.permutations(range(n)) for flip in (False, True)]


def middle_points(frames, phantom, labelling):
    """Middle-wire image points (m, 2) px, probe points (m, 3) mm, frame index and N index (m,)
    of the segmented ``frames`` under ``labelling`` (see :func:`_labellings`)."""
    perm, flip = labelling
    px, probe, fid, wid = [], [], [], []
    for f in frames:
        if f.lines is None:
            continue
        for j, nw in enumerate(phantom.nwires):
            line = f.lines[perm[j]][::-1] if flip else f.lines[perm[j]]
            p = f.phantom_to_probe @ np.r_[nw.middle_point_mm(middle_alpha(line)), 1.0]
            px.append(line[1])
            probe.append(p[:3])
            fid.append(f.index)
            wid.append(j)
    return (np.array(px).reshape(-1, 2), np.array(probe).reshape(-1, 3), np.array(fid, dtype=int),
            np.array(wid, dtype=int))


def choose_labelling(frames, phantom):
    """The labelling whose linear ImageToProbe fits the recording best (least median error)."""
    best, best_err = None, np.inf
    for lab in _labellings(len(phantom.nwires)):
        px, probe, _, _ = middle_points(frames, phantom, lab)
        err = float(np.median(reprojection_errors_mm(linear_image_to_probe(px, probe), px, probe)))
        if err < best_err:
            best, best_err = lab, err
    return best


def _error_report(M, frames, phantom, labelling) -> dict:
    """fCal's 3-D reprojection errors of ImageToProbe ``M`` on ``frames``: mean and std of the
    smallest 95 %, the untrimmed mean, and per N (its middle wire's name)."""
    px, probe, _, wid = middle_points(frames, phantom, labelling)
    if len(px) == 0:
        return {"frames": 0, "mean_mm": None, "std_mm": None, "untrimmed_mean_mm": None, "per_wire": {}}
    err = reprojection_errors_mm(M, px, probe)
    st = trimmed_error_stats(err)
    per = {nw.wires[1].name: {"mean_mm": float(err[wid == j].mean()), "std_mm": float(err[wid == j].std())}
           for j, nw in enumerate(phantom.nwires)}
    return {"frames": int(len(px) // len(phantom.nwires)), "mean_mm": st["mean"], "std_mm": st["std"],
            "untrimmed_mean_mm": float(err.mean()), "per_wire": per}


def calibrate_nwire(frames, phantom, validation=None) -> dict:
    """ImageToProbe from segmented frames; errors on them and on the validation frames.

    Parameters
    ----------
    frames : list of FrameLines
        :func:`segment_recording` of the calibration recording.
    phantom : NWirePhantom
    validation : list of FrameLines, optional
        Of the validation recording.

    Returns
    -------
    dict
        ``solution`` (ImageToProbeSolution), ``labelling``, ``frames_total``, ``frames_used``,
        ``rejected`` ({frame: reason}), ``calibration_errors``, ``inlier_errors``,
        ``validation_errors`` (PRE3D, mm), ``validation_rejected``.

    Raises
    ------
    ValueError
        Below ``MIN_FRAMES`` usable frames (how many, and why the others were not).
    """
    usable = [f for f in frames if f.lines is not None]
    rejected = {f.index: f.reason for f in frames if f.lines is None}
    if len(usable) < MIN_FRAMES:
        raise ValueError(f"calibration: {len(usable)} usable frames of {len(frames)}, at least {MIN_FRAMES} "
                         f"needed; rejected: {_reason_counts(rejected)}")
    lab = choose_labelling(usable, phantom)
    px, probe, fid, _ = middle_points(usable, phantom, lab)
    sol = solve_image_to_probe(px, probe, fid, min_frames=MIN_FRAMES)
    rejected.update(sol.rejected)
    used = [f for f in usable if f.index not in sol.rejected]
    return {"solution": sol, "labelling": lab, "frames_total": len(frames), "frames_used": len(used),
            "rejected": dict(sorted(rejected.items())),
            "calibration_errors": _error_report(sol.matrix, usable, phantom, lab),
            "inlier_errors": _error_report(sol.matrix, used, phantom, lab),
            "validation_errors": None if validation is None else _error_report(sol.matrix, validation, phantom, lab),
            "validation_rejected": None if validation is None else
            {f.index: f.reason for f in validation if f.lines is None}}


def _reason_counts(rejected: dict) -> str:
    """'12 x why, 3 x other' for a {frame: reason} map."""
    counts: dict = {}
    for r in rejected.values():
        counts[r] = counts.get(r, 0) + 1
    return ", ".join(f"{n} x {r}" for r, n in sorted(counts.items(), key=lambda kv: -kv[1])) or "none"
