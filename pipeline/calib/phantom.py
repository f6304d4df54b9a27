"""A PLUS device-set file's N-wire phantom: its wires, their intersections and ``PhantomToReference``.

PLUS (PlusLib ``PlusFidSegmentation::ReadConfiguration``) reads ``PhantomDefinition/Geometry/Pattern``
elements of ``Type="NWire"``, each with three ``Wire`` elements (``EndPointFront``, ``EndPointBack``,
mm, phantom frame); the first and third wires are parallel and the middle one crosses them (all
three in one plane).  ``IntersectPosW12`` and ``IntersectPosW32`` are the points where the lines of
wires 1 and 3 meet the line of wire 2.  The phantom's registration is the ``CoordinateDefinitions``
transform ``From="Phantom" To="Reference"`` (mm).

The file is parsed by ``defusedxml``: a device-set file needs no DTD entities, so any entity
declaration (a "billion laughs" bomb, an external entity reading a local file) is refused before it
expands, whatever the expat version Python links; only regular files up to
:data:`MAX_PHANTOM_BYTES` are read.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import defusedxml
import defusedxml.ElementTree as DET
import numpy as np

from usvs.render.schema import read_regular_file

__all__ = ["Wire", "NWire", "NWirePhantom", "load_phantom", "read_transform"]

#: wires 1 and 3 of an N are parallel within this (sine of their angle)
PARALLEL_TOLERANCE = 1e-3
#: the wires of an N lie in one plane within this (mm)
COPLANAR_TOLERANCE_MM = 1e-3
#: largest device-set file read (bytes); PLUS's are a few tens of kB
MAX_PHANTOM_BYTES = 8 << 20
#: ``ApproximateSpacingMmPerPixel`` accepted (mm/px)
SPACING_RANGE_MM = (1e-3, 10.0)
#: wire end points within this of the phantom's origin (mm): a phantom fits in a water bath
MAX_COORDINATE_MM = 1e4
#: largest |R^T R - I| entry of PhantomToReference's rotation part (PLUS prints 6 digits)
RIGID_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Wire:
    """One wire of a phantom.

    Attributes
    ----------
    name : str
    front_mm, back_mm : ndarray, shape (3,)
        Its end points (mm, phantom frame).
    """

    name: str
    front_mm: np.ndarray
    back_mm: np.ndarray


@dataclass(frozen=True)
class NWire:
    """Three wires in an N.

    Attributes
    ----------
    wires : tuple of Wire
        Wires 1, 2 (the diagonal) and 3.
    w12_mm, w32_mm : ndarray, shape (3,)
        Where wires 1 and 3 meet wire 2's line (mm, phantom frame).
    """

    wires: tuple[Wire, Wire, Wire]
    w12_mm: np.ndarray
    w32_mm: np.ndarray

    @property
    def outer_separation_mm(self) -> float:
        """Distance between the parallel wires 1 and 3 (mm)."""
        a, c = self.wires[0], self.wires[2]
        d = (a.back_mm - a.front_mm) / np.linalg.norm(a.back_mm - a.front_mm)
        v = c.front_mm - a.front_mm
        return float(np.linalg.norm(v - (v @ d) * d))

    @property
    def alpha_range(self) -> tuple[float, float]:
        """The ratio ``alpha`` (see :meth:`middle_point_mm`) at the middle wire's two end points."""
        seg = self.w32_mm - self.w12_mm
        a = [float((w - self.w12_mm) @ seg / (seg @ seg)) for w in (self.wires[1].front_mm, self.wires[1].back_mm)]
        return min(a), max(a)

    def middle_point_mm(self, alpha: float) -> np.ndarray:
        """The middle wire's point whose image lies ``alpha`` of the way from the first dot to the third
        (PlusLib ``vtkPlusProbeCalibrationAlgo::AddPositionsPerImage``).

        Parameters
        ----------
        alpha : float
            :func:`~usvs.pipeline.calib.nwire.middle_alpha` of the frame's dots.

        Returns
        -------
        ndarray, shape (3,)
            The point (mm, phantom frame).
        """
        return self.w12_mm + alpha * (self.w32_mm - self.w12_mm)


@dataclass(frozen=True)
class NWirePhantom:
    """The N-wire phantom of a PLUS device-set file.

    Attributes
    ----------
    name : str
        The ``Description``'s name, else the file's stem.
    nwires : tuple of NWire
    phantom_to_reference : ndarray, shape (4, 4)
        ``PhantomToReference`` (mm).
    source : str
        The file it was read from.
    approximate_spacing_mm : float or None
        ``Segmentation/ApproximateSpacingMmPerPixel`` (mm/px), None when absent.
    """

    name: str
    nwires: tuple[NWire, ...]
    phantom_to_reference: np.ndarray
    source: str
    approximate_spacing_mm: float | None = None


def _floats(text: str | None, n: int, where: str) -> np.ndarray:
    try:
        v = np.array([float(t) for t in (text or "").split()])
    except ValueError:
        v = np.array([])
    if v.size != n or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: expected {n} numbers, got {text!r}")
    if np.any(np.abs(v) > MAX_COORDINATE_MM):
        raise ValueError(f"{where}: {text!r} (allowed: |value| <= {MAX_COORDINATE_MM:g} mm)")
    return v


def read_transform(root: ET.Element, frm: str, to: str, where: str, rigid: bool = False) -> np.ndarray:
    """The ``Transform From=frm To=to`` of a PLUS XML tree.

    Parameters
    ----------
    root : xml.etree.ElementTree.Element
    frm, to : str
        The coordinate frames' names (``Phantom``, ``Reference``).
    where : str
        Begins the error line (the file).
    rigid : bool, optional
        Check that its rotation part is a rotation.

    Returns
    -------
    ndarray, shape (4, 4)
        (mm).

    Raises
    ------
    ValueError
        Absent, not 16 finite numbers, or (``rigid``) not rigid.
    """
    for t in root.iter("Transform"):
        if t.get("From") == frm and t.get("To") == to:
            m = _floats(t.get("Matrix"), 16, f"{where}: Transform {frm}To{to} Matrix").reshape(4, 4)
            if not np.allclose(m[3], [0, 0, 0, 1]):
                raise ValueError(f"{where}: Transform {frm}To{to}: last row must be 0 0 0 1, got {m[3].tolist()}")
            r = m[:3, :3]
            err = float(np.abs(r.T @ r - np.eye(3)).max())
            if rigid and (err > RIGID_TOLERANCE or np.linalg.det(r) <= 0):
                raise ValueError(f"{where}: Transform {frm}To{to}: the rotation part is not a rotation "
                                 f"(|R^T R - I| = {err:.3g}, allowed <= {RIGID_TOLERANCE:g})")
            return m
    raise ValueError(f"{where}: no <Transform From=\"{frm}\" To=\"{to}\"> in CoordinateDefinitions")


def _closest_on_first(p0, d0, p1, d1) -> tuple[np.ndarray, float]:
    """Point of line (p0, d0) closest to line (p1, d1), and the lines' distance (mm)."""
    n = np.cross(d0, d1)
    nn = float(n @ n)
    if nn < 1e-18:
        return p0, np.inf
    t = np.cross(p1 - p0, d1) @ n / nn
    s = np.cross(p1 - p0, d0) @ n / nn
    return p0 + t * d0, float(np.linalg.norm(p0 + t * d0 - (p1 + s * d1)))


def _nwire(pattern: ET.Element, k: int, where: str) -> NWire:
    wires = []
    for j, w in enumerate(pattern.findall("Wire")):
        wname = w.get("Name", f"wire {j + 1}")
        wires.append(Wire(wname, _floats(w.get("EndPointFront"), 3, f"{where}: pattern {k + 1} wire {wname!r} EndPointFront"),
                          _floats(w.get("EndPointBack"), 3, f"{where}: pattern {k + 1} wire {wname!r} EndPointBack")))
    if len(wires) != 3:
        raise ValueError(f"{where}: NWire pattern {k + 1} has {len(wires)} wires, an N needs 3")
    d = [w.back_mm - w.front_mm for w in wires]
    if any(np.linalg.norm(v) == 0 for v in d):
        raise ValueError(f"{where}: NWire pattern {k + 1}: a wire's two end points coincide")
    d = [v / np.linalg.norm(v) for v in d]
    if np.linalg.norm(np.cross(d[0], d[2])) > PARALLEL_TOLERANCE:
        raise ValueError(f"{where}: NWire pattern {k + 1}: wires 1 and 3 are not parallel")
    w12, g12 = _closest_on_first(wires[0].front_mm, d[0], wires[1].front_mm, d[1])
    w32, g32 = _closest_on_first(wires[2].front_mm, d[2], wires[1].front_mm, d[1])
    if max(g12, g32) > COPLANAR_TOLERANCE_MM:
        raise ValueError(f"{where}: NWire pattern {k + 1}: the middle wire does not cross wires 1 and 3 "
                         f"(gaps {g12:.3g}, {g32:.3g} mm)")
    if np.linalg.norm(w32 - w12) < COPLANAR_TOLERANCE_MM:
        raise ValueError(f"{where}: NWire pattern {k + 1}: wires 1 and 3 coincide (an N needs them apart)")
    return NWire(tuple(wires), w12, w32)


def load_phantom(path) -> NWirePhantom:
    """Read a PLUS device-set (or phantom) XML file's N-wire ``PhantomDefinition`` and its
    ``Phantom`` to ``Reference`` transform.

    Parameters
    ----------
    path : str or pathlib.Path

    Returns
    -------
    NWirePhantom

    Raises
    ------
    ValueError
        Naming the file and what is wrong (missing, too large, not XML, entities declared, no
        NWire pattern, a malformed N, a bad transform or spacing).
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such phantom file (a PLUS device-set XML with a PhantomDefinition, "
                         "or 'crossed-strings')")
    text = read_regular_file(path, "phantom", MAX_PHANTOM_BYTES)
    try:
        root = DET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"{path}: not a PLUS XML file ({exc})") from None
    except defusedxml.DefusedXmlException as exc:
        raise ValueError(f"{path}: refused: the XML declares entities or a DTD a PLUS device-set file "
                         f"does not need ({exc})") from None
    definition = root if root.tag == "PhantomDefinition" else root.find(".//PhantomDefinition")
    if definition is None:
        raise ValueError(f"{path}: no <PhantomDefinition> element (not a PLUS phantom or device-set file)")
    patterns = [p for p in definition.iter("Pattern") if p.get("Type") == "NWire"]
    if not patterns:
        kinds = sorted({p.get("Type", "?") for p in definition.iter("Pattern")})
        raise ValueError(f"{path}: PhantomDefinition has no Pattern of Type=\"NWire\""
                         + (f" (only {', '.join(kinds)})" if kinds else ""))
    nwires = tuple(_nwire(p, k, str(path)) for k, p in enumerate(patterns))
    desc = definition.find("Description")
    name = desc.get("Name", path.stem) if desc is not None else path.stem
    return NWirePhantom(name, nwires, read_transform(root, "Phantom", "Reference", str(path), rigid=True), str(path),
                        _approximate_spacing(root, str(path)))


def _approximate_spacing(root: ET.Element, where: str) -> float | None:
    seg = root.find(".//Segmentation")
    text = None if seg is None else seg.get("ApproximateSpacingMmPerPixel")
    if text is None:
        return None
    v = _floats(text, 1, f"{where}: Segmentation ApproximateSpacingMmPerPixel")[0]
    lo, hi = SPACING_RANGE_MM
    if not lo <= v <= hi:
        raise ValueError(f"{where}: Segmentation ApproximateSpacingMmPerPixel = {text} "
                         f"(allowed: {lo:g} to {hi:g} mm per pixel)")
    return float(v)
