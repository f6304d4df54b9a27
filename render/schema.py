"""File schemas: reading a scenario file safely and validating it against a pydantic v2 model.

Every kind of file usvs reads (render scenes, probe and instrument servo scenarios, the sequence
header and records, and the tables other parts add) is declared once as a pydantic model with
``extra="forbid"`` whose fields carry their type, range and finiteness.  This module is the one
place that turns a :class:`pydantic.ValidationError` into the one line usvs prints
(``FILE: FIELD = VALUE: what is wrong (allowed: RANGE)``), and that reads a TOML file only when it
is a regular file under :data:`MAX_SCENARIO_BYTES`.

It lives in ``usvs.render`` because the render scenes are the lowest layer that reads files and
``render`` may import nothing of ``pipeline``; the servo scenarios, the sequence files and the
CLI import it from here.
"""
from __future__ import annotations

import math
import os
import stat
import types
import typing
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["FileModel", "MAX_SCENARIO_BYTES", "read_regular_file", "validate", "error_line",
           "number", "integer", "vector", "flag", "describe_field", "number_or_text"]

#: a scenario file larger than this is refused unread (the built-in ones are < 4 kB)
MAX_SCENARIO_BYTES = 1 << 20
#: the value shown in an error line is cut to this many characters
_MAX_VALUE_CHARS = 60


class FileModel(BaseModel):
    """Base of every file schema: unknown fields are errors, values are not coerced from strings."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def number(lo: float | None = None, hi: float | None = None, *, gt: float | None = None, lt: float | None = None,
           doc: str = "", default: Any = ...):
    """A finite float field in ``[lo, hi]`` (or ``(gt, lt)``); an int is accepted, a string is not.

    Parameters
    ----------
    lo, hi : float, optional
        Closed bounds.
    gt, lt : float, optional
        Open bounds.
    doc : str, optional
        The field's description (with its unit).
    default : optional
        The default; none given: the field is required.

    Returns
    -------
    pydantic.fields.FieldInfo
    """
    return Field(default, strict=True, allow_inf_nan=False, ge=lo, le=hi, gt=gt, lt=lt, description=doc)


def integer(lo: int | None = None, hi: int | None = None, *, doc: str = "", default: Any = ...):
    """A whole-number field in ``[lo, hi]`` (``1.5`` or ``"3"`` is an error, not rounded).

    Parameters
    ----------
    lo, hi : int, optional
        Closed bounds.
    doc : str, optional
        The field's description.
    default : optional
        The default; none given: the field is required.

    Returns
    -------
    pydantic.fields.FieldInfo
    """
    return Field(default, strict=True, ge=lo, le=hi, description=doc)


def flag(doc: str = "", default: Any = ...):
    """A true/false field (``"no"`` is an error, not true).

    Parameters
    ----------
    doc : str, optional
        The field's description.
    default : optional
        The default; none given: the field is required.

    Returns
    -------
    pydantic.fields.FieldInfo
    """
    return Field(default, strict=True, description=doc)


def vector(n: int, lo: float | None = None, hi: float | None = None):
    """The type of a list of ``n`` finite numbers, each in ``[lo, hi]``.

    Parameters
    ----------
    n : int
        Entries.
    lo, hi : float, optional
        Closed bounds of each.

    Returns
    -------
    typing.Annotated
        An annotation for a model field.
    """
    item = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=lo, le=hi)]
    return Annotated[list[item], Field(min_length=n, max_length=n)]


def number_or_text(text: str):
    """A value given as text (a ``name=value`` option, a CSV cell) as a file would hold it.

    Parameters
    ----------
    text : str

    Returns
    -------
    int, float or str
        A whole number, else a number, else the text itself (which a strict schema then refuses by name).
    """
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_regular_file(path: Path, what: str, limit: int = MAX_SCENARIO_BYTES) -> str:
    """The text of ``path`` if it is a regular file of at most ``limit`` bytes.

    A FIFO, a device (``/dev/zero``) or a folder is refused before it is opened for reading, so
    neither blocks nor reads without bound.

    Parameters
    ----------
    path : pathlib.Path
    what : str
        The file kind, for error lines.
    limit : int, optional
        Largest size accepted (bytes).

    Returns
    -------
    str

    Raises
    ------
    ValueError
        One line if the file cannot be read, is not regular, is too large or is not UTF-8.
    """
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"{what} file {path}: cannot read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} file {path}: not a regular file")
    if st.st_size > limit:
        raise ValueError(f"{what} file {path}: {st.st_size} bytes, larger than the {limit} allowed")
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise ValueError(f"{what} file {path}: cannot read ({exc.strerror})") from None
    if len(data) > limit:
        raise ValueError(f"{what} file {path}: larger than the {limit} bytes allowed")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} file {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def validate(model: type[BaseModel], data: Any, where: str, context: dict | None = None) -> BaseModel:
    """``model.model_validate(data)``, a ValidationError turned into one ValueError line.

    Parameters
    ----------
    model : type of pydantic.BaseModel
    data : object
        The parsed file.
    where : str
        Begins the error line (``"render scene file PATH"``).
    context : dict, optional
        Passed to the model's validators.

    Returns
    -------
    pydantic.BaseModel
        The validated instance.

    Raises
    ------
    ValueError
        ``WHERE: FIELD = VALUE: what is wrong (allowed: RANGE)`` (:func:`error_line`).
    """
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        raise ValueError(f"{where}: {error_line(exc, model)}") from None


def error_line(exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """The first error of ``exc`` in one line, with the count of further errors.

    Parameters
    ----------
    exc : pydantic.ValidationError
    model : type of pydantic.BaseModel, optional
        Its model, to name the allowed range and fields.

    Returns
    -------
    str
        ``FIELD = VALUE: what is wrong (allowed: RANGE)``.
    """
    errors = exc.errors(include_url=False)
    err = errors[0]
    loc = _loc_text(err["loc"])
    value = _value_text(err.get("input"))
    what = _problem(err)
    allowed = describe_field(model, err["loc"]) if model is not None else None
    if err["type"] == "extra_forbidden":
        names = _field_names(model, err["loc"][:-1]) if model is not None else None
        allowed = "fields " + ", ".join(names) if names else None
    line = f"{loc}" if err["type"] in ("missing", "extra_forbidden") or value is None else f"{loc} = {value}"
    line = f"{line}: {what}" if loc else what
    if allowed:
        line += f" (allowed: {allowed})"
    if len(errors) > 1:
        line += f"; and {len(errors) - 1} more error(s)"
    return line


def _loc_text(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not str(part).startswith("function-") and str(part) not in ("list[...]",):
            out += ("." if out else "") + str(part)
    return out


def _value_text(value) -> str | None:
    if isinstance(value, dict):
        return None
    text = repr(value)
    return text if len(text) <= _MAX_VALUE_CHARS else text[:_MAX_VALUE_CHARS - 3] + "..."


_PROBLEMS = {"missing": "missing", "extra_forbidden": "unknown field", "finite_number": "not a finite number",
             "float_type": "not a number", "int_type": "not a whole number", "bool_type": "not true or false",
             "string_type": "not a text string", "list_type": "not a list", "model_type": "not a table",
             "dict_type": "not a table", "too_short": "too few entries", "too_long": "too many entries",
             "literal_error": "not one of the allowed values", "int_from_float": "not a whole number",
             "greater_than_equal": "out of range", "greater_than": "out of range", "less_than_equal": "out of range",
             "less_than": "out of range"}


def _problem(err: dict) -> str:
    kind = err["type"]
    if kind in _PROBLEMS:
        return _PROBLEMS[kind]
    if kind == "value_error":
        return str(err.get("ctx", {}).get("error", err["msg"]))
    return err["msg"][0].lower() + err["msg"][1:]


def _unwrap(annotation):
    """The model class inside ``annotation`` (``list[M]``, ``M | None``, ``Annotated[M, ...]``), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _unwrap(arg)
        if found is not None:
            return found
    return None


def _field(model, loc):
    """The ``FieldInfo`` at ``loc`` (skipping list indices) and its element annotation."""
    info, cur = None, model
    for part in loc:
        if isinstance(part, int) or cur is None:
            continue
        fields = getattr(cur, "model_fields", {})
        if part not in fields:
            return info if part in ("list[...]",) else None
        info = fields[part]
        cur = _unwrap(info.annotation)
    return info


def _field_names(model, loc) -> list[str] | None:
    cur = model
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(cur, "model_fields", {})
        if part not in fields:
            return None
        cur = _unwrap(fields[part].annotation)
    return sorted(getattr(cur, "model_fields", {})) or None


def _bounds(metadata) -> tuple:
    lo = hi = None
    lo_open = hi_open = False
    for m in metadata:
        for name, is_lo, open_ in (("ge", True, False), ("gt", True, True), ("le", False, False), ("lt", False, True)):
            v = getattr(m, name, None)
            if v is not None:
                if is_lo:
                    lo, lo_open = v, open_
                else:
                    hi, hi_open = v, open_
    return lo, lo_open, hi, hi_open


def _element_metadata(annotation) -> list:
    """The constraints of a list's elements (``list[Annotated[float, ...]]``)."""
    for arg in typing.get_args(annotation):
        meta = getattr(arg, "__metadata__", None)
        if meta:
            out = []
            for m in meta:
                out.extend(getattr(m, "metadata", [m]))
            return out
        found = _element_metadata(arg)
        if found:
            return found
    return []


def describe_field(model, loc) -> str | None:
    """The allowed values of a model's field in words (type and range).

    Parameters
    ----------
    model : type of pydantic.BaseModel
    loc : tuple
        The field's location (pydantic's ``loc``: names and list indices).

    Returns
    -------
    str or None
        E.g. ``a finite number in [0, 1]``; None if unknown.
    """
    info = _field(model, loc)
    if info is None:
        return None
    ann, metadata = info.annotation, list(info.metadata)
    if typing.get_origin(ann) in (typing.Union, types.UnionType):  # ``X | None``: X
        ann = next(a for a in typing.get_args(ann) if a is not type(None))
    if hasattr(ann, "__metadata__"):  # Annotated[X, FieldInfo(...)]
        for m in ann.__metadata__:
            metadata.extend(getattr(m, "metadata", [m]))
        ann = ann.__origin__
    origin = typing.get_origin(ann)
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(ann))
    kind = {float: "a finite number", int: "a whole number", bool: "true or false", str: "text"}.get(ann)
    if origin is list:
        lengths = [getattr(m, "min_length", None) for m in metadata]
        n = next((v for v in lengths if v), None)
        elem = typing.get_args(ann)[0] if typing.get_args(ann) else None
        base = getattr(elem, "__origin__", elem)
        kind = f"{n} numbers" if base is float and n else ("a list of tables" if _unwrap(ann) else "a list")
        metadata = _element_metadata(ann) or metadata
    if kind is None:
        return None
    words = _range_words(*_bounds(metadata))
    return kind + ("," + words.replace(" in ", " each in ", 1) if origin is list and words else words)


def _range_words(lo, lo_open, hi, hi_open) -> str:
    def fmt(v):
        return f"{v:g}" if isinstance(v, float) and not math.isinf(v) else str(v)
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {fmt(lo)}"
    if hi is not None:
        return f" {'<' if hi_open else '<='} {fmt(hi)}"
    return ""
