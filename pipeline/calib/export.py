"""The calibration in the field's formats: PLUS's XML and an ITK transform file for 3D Slicer.

* PLUS: ``<ProbeCalibrationResult version="2.0">`` as fCal's ``*.Calibration.results.xml`` (PlusLib
  ``vtkPlusProbeCalibrationAlgo::GetXMLCalibrationResultAndErrorReport``): ``CalibrationResults/
  Transform From="Image" To="Probe" Matrix="..."`` (row-major 4x4, mm) and ``ErrorReport/
  ReprojectionError3DStatistics``; the ``Transform`` element is also what a device-set file's
  ``CoordinateDefinitions`` holds, so it can be pasted there.
* ITK (``.tfm`` / ``.txt``, "Insight Transform File V1.0", ``AffineTransform_double_3_3``): 3D Slicer
  reads such a file as a linear transform whose ``ToParent`` is ImageToProbe.  ITK files hold the
  resampling direction (``FromParent``) in LPS, so the file holds ``D M^-1 D`` with
  ``D = diag(-1, -1, 1)`` (Slicer's ``vtkITKTransformConverter``).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

__all__ = ["write_plus_xml", "write_itk_transform", "ITK_SUFFIXES", "RAS_TO_LPS"]

ITK_SUFFIXES = (".tfm", ".txt")
#: RAS <-> LPS
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _matrix_text(M: np.ndarray) -> str:
    return "\n" + "\n".join("        " + "\t".join(f"{v:.9g}" for v in row) for row in M) + "\n      "


def write_plus_xml(path, image_to_probe: np.ndarray, calibration_errors: dict, validation_errors: dict | None):
    """Write ImageToProbe and the 3-D reprojection errors as fCal's results XML.

    Parameters
    ----------
    path : str or pathlib.Path
        The XML file.
    image_to_probe : ndarray, shape (4, 4)
        ImageToProbe (mm; pixel (0, 0) the origin).
    calibration_errors : dict
        ``mean_mm``, ``std_mm``: PRE3D on the calibration frames (mm).
    validation_errors : dict or None
        The same on the validation frames, if any.
    """
    root = ET.Element("ProbeCalibrationResult", version="2.0")
    results = ET.SubElement(root, "CalibrationResults")
    ET.SubElement(results, "Transform", From="Image", To="Probe", Matrix=_matrix_text(image_to_probe))
    stats = {"CalibrationMeanMm": calibration_errors["mean_mm"], "CalibrationStdDevMm": calibration_errors["std_mm"]}
    if validation_errors and validation_errors.get("mean_mm") is not None:
        stats = {"ValidationMeanMm": validation_errors["mean_mm"], "ValidationStdDevMm": validation_errors["std_mm"],
                 **stats}
    report = ET.SubElement(root, "ErrorReport")
    ET.SubElement(report, "ReprojectionError3DStatistics", {k: f"{v:.6g}" for k, v in stats.items()})
    ET.indent(root, "  ")
    Path(path).write_text(ET.tostring(root, encoding="unicode") + "\n")


def write_itk_transform(path, image_to_probe: np.ndarray):
    """Write ImageToProbe as an ITK affine transform file that 3D Slicer loads (see module notes).

    Parameters
    ----------
    path : str or pathlib.Path
        Ends in ``.tfm`` or ``.txt``.
    image_to_probe : ndarray, shape (4, 4)
        ImageToProbe (mm), RAS.

    Raises
    ------
    ValueError
        Another suffix.
    """
    path = Path(path)
    if path.suffix.lower() not in ITK_SUFFIXES:
        raise ValueError(f"{path}: an ITK transform file must end in {' or '.join(ITK_SUFFIXES)}")
    F = RAS_TO_LPS @ np.linalg.inv(image_to_probe) @ RAS_TO_LPS
    params = " ".join(f"{v:.17g}" for v in np.r_[F[:3, :3].ravel(), F[:3, 3]])
    path.write_text("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
                    f"Parameters: {params}\nFixedParameters: 0 0 0\n")
