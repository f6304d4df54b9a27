"""Strict JSON for results: what ``--json`` prints and the result files hold."""
from __future__ import annotations

import json
import math

__all__ = ["json_text"]


def _strict(obj):
    """``obj`` with every non-finite float (a quantity never measured: inf, NaN) as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def json_text(obj, indent: int | None = None) -> str:
    """``obj`` as strict JSON (RFC 8259: no ``Infinity`` or ``NaN``, which jq and most parsers
    refuse): non-finite floats become ``null``.

    Parameters
    ----------
    obj : dict, list or scalar
        JSON-able (tuples become lists).
    indent : int, optional
        As :func:`json.dumps`.

    Returns
    -------
    str
    """
    return json.dumps(_strict(obj), indent=indent, allow_nan=False)
