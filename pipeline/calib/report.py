"""``usvs calibrate --from``: a recording's calibration as one result (PLUS's and usvs's conventions).

PLUS's ImageToProbe maps a pixel ``[u, v, 0, 1]`` (u column, v row, pixel indices of the ``MF``
oriented frame: row 0 nearest the transducer) to the probe marker's frame, mm.  usvs's convention
(Krupa & Chaumette eq. 1) is ``^nT_s`` with the image frame F_s at the image centre ``(x_c, y_c)
= (width / 2, height / 2)`` px, in m, and the pixel size ``S_x, S_y`` (m/px):

    ImageToProbe [u, v, 0, 1] = ^nT_s [S_x (u - x_c), S_y (v - y_c), 0, 1]   (mm <-> m)

so ``^nR_s = R`` and ``^nt_s = t + R [S_x x_c, S_y y_c, 0]``.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from usvs.pipeline.calib.solve import calibrate_nwire, segment_recording

__all__ = ["nwire_result", "usvs_convention", "MM_PER_M"]

MM_PER_M = 1000.0


def usvs_convention(sol, image_shape) -> dict:
    """A PLUS ImageToProbe solution in usvs's convention (module docstring).

    Parameters
    ----------
    sol : ImageToProbeSolution
    image_shape : (int, int)
        Frame (rows, cols); the centre is ``(cols / 2, rows / 2)`` px.

    Returns
    -------
    dict
        ``nTs`` (4x4, m), ``nts_m``, ``nRs_rotation_vector_rad``, ``pixel_size_m`` (m/px), ``center_px``.
    """
    rows, cols = image_shape
    center = np.array([cols / 2.0, rows / 2.0])
    t_center_mm = sol.t_mm + sol.R[:, :2] @ (np.asarray(sol.scale_mm) * center)
    nTs = np.eye(4)
    nTs[:3, :3], nTs[:3, 3] = sol.R, t_center_mm / MM_PER_M
    return {"nTs": nTs.tolist(), "nts_m": (t_center_mm / MM_PER_M).tolist(),
            "nRs_rotation_vector_rad": pin.log3(sol.R).tolist(),
            "pixel_size_m": [s / MM_PER_M for s in sol.scale_mm], "center_px": center.tolist()}


def _rejected_list(rejected: dict) -> list:
    return [{"frame": int(k), "reason": r} for k, r in sorted(rejected.items())]


def nwire_result(cal_seq, phantom, val_seq=None, progress=None) -> dict:
    """Calibrate a PLUS recording on an N-wire phantom, with errors on a validation recording.

    Parameters
    ----------
    cal_seq : PlusSequence
        The calibration recording.
    phantom : NWirePhantom
    val_seq : PlusSequence, optional
        The validation recording.
    progress : tqdm, optional
        Advanced per frame segmented.

    Returns
    -------
    dict
        JSON-ready: ``image_to_probe`` (4x4, mm), ``pixel_size_mm``, their sigmas, ``usvs``
        (:func:`usvs_convention`), frames used and rejected, PRE3D errors (mm), the labelling.

    Raises
    ------
    ValueError
        Naming the file: a transform the solve needs absent, or too few usable frames (segmented,
        or left after outlier rejection).
    """
    frames = segment_recording(cal_seq, phantom, progress=progress)
    val = None if val_seq is None else segment_recording(val_seq, phantom, progress=progress)
    r = calibrate_nwire(frames, phantom, val)
    sol = r["solution"]
    ce, ve = r["calibration_errors"], r["validation_errors"]
    perm, flip = r["labelling"]
    return {
        "recording": str(cal_seq.path), "validation": None if val_seq is None else str(val_seq.path),
        "phantom": phantom.name, "phantom_file": phantom.source,
        "image_to_probe": sol.matrix.tolist(),
        "pixel_size_mm": list(sol.scale_mm), "sigma_pixel_size_mm": sol.sigma_scale_mm.tolist(),
        "sigma_image_origin_mm": sol.sigma_t_mm.tolist(),
        "sigma_rotation_deg": np.degrees(sol.sigma_rotation_rad).tolist(),
        "usvs": usvs_convention(sol, cal_seq.frame_shape),
        "frames_total": r["frames_total"], "frames_used": r["frames_used"],
        "frames_rejected": len(r["rejected"]), "rejected": _rejected_list(r["rejected"]),
        "calibration_pre3d_mean_mm": ce["mean_mm"], "calibration_pre3d_std_mm": ce["std_mm"],
        "validation_pre3d_mean_mm": None if ve is None else ve["mean_mm"],
        "validation_pre3d_std_mm": None if ve is None else ve["std_mm"],
        "calibration_errors": ce, "inlier_errors": r["inlier_errors"], "validation_errors": ve,
        "validation_rejected": None if val is None else _rejected_list(r["validation_rejected"]),
        "labelling": {"image_line_of_nwire": list(perm), "first_wire_at_larger_x": bool(flip)},
        "error_definition": "PLUS fCal's PRE3D: |ImageToProbe [u,v,0,1] - middle-wire point in the probe frame|, "
                            "mean and std of the smallest 95 %",
    }
