"""Output-path safety, checked by every command before its run starts.

An output never replaces an input: paths are compared after resolving ``..`` and symlinks, and an
output inside a folder being read (a sequence, a folder of frames) is refused, as is an output
that is another output.  Each target must be writable where it is to be written (a trial file is
created and removed in the nearest existing folder), so that a read-only or impossible target
(``/proc/x.rrd``) fails in one line before hours of work, not after.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["resolved", "check_outputs", "check_writable_file", "check_writable_folder", "check_recording"]

#: the first bytes of a Rerun .rrd file (its stream header: "RRF" and a format version)
RRD_MAGIC = b"RRF"


def resolved(path: str | os.PathLike) -> Path:
    """A path made absolute with ``~``, ``..`` and every existing symlink resolved.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    pathlib.Path
    """
    return Path(path).expanduser().resolve(strict=False)


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_outputs(inputs=(), files: dict | None = None, folders: dict | None = None) -> None:
    """Refuse, with one ValueError line naming the option, an output that is or lies inside an
    input, that is another output, or that cannot be written.

    Parameters
    ----------
    inputs : iterable of path
        What the command reads (files or folders); None entries and names that are no path (a
        built-in scenario) are skipped.
    files : dict, optional
        ``{option: path}`` of output files (``"--rrd": "run.rrd"``); None paths are skipped.
    folders : dict, optional
        ``{option: path}`` of output folders (``"--plots"``, ``"--out"`` of ``usvs render``); an
        output file inside one is allowed (``--rrd seq/run.rrd``), the folder's own files excepted
        by their writer.

    Raises
    ------
    ValueError
        One line naming the option and its path.
    """
    ins = [(p, resolved(p)) for p in inputs if p is not None and os.path.lexists(p)]
    outs = [(opt, p, resolved(p), False) for opt, p in (files or {}).items() if p is not None]
    outs += [(opt, p, resolved(p), True) for opt, p in (folders or {}).items() if p is not None]
    for opt, given, path, is_folder in outs:
        for src, src_path in ins:
            if _inside(path, src_path):
                what = "is" if path == src_path else "is inside"
                raise ValueError(f"{opt} {given}: {what} the input {src}; an output never replaces an input")
            if is_folder and src_path.parent == path and _written_by_sequence(src_path.name):
                raise ValueError(f"{opt} {given}: holds the input {src}, which writing the sequence would replace")
    for i, (opt, given, path, folder) in enumerate(outs):
        for opt2, given2, path2, folder2 in outs[i + 1:]:
            if path == path2:
                raise ValueError(f"{opt2} {given2}: the same path as {opt} {given}")
            for (f_opt, f_given, f_path, f_folder), (d_opt, d_given, d_path, d_folder) in (
                    ((opt, given, path, folder), (opt2, given2, path2, folder2)),
                    ((opt2, given2, path2, folder2), (opt, given, path, folder))):
                if d_folder and not f_folder and f_path.parent == d_path and _written_by_sequence(f_path.name):
                    raise ValueError(f"{f_opt} {f_given}: a file the sequence in {d_opt} {d_given} writes")
    for opt, given, path, is_folder in outs:
        (check_writable_folder if is_folder else check_writable_file)(path, f"{opt} {given}")


def _written_by_sequence(name: str) -> bool:
    return name == "sequence.jsonl" or name.startswith("frame_") or name == ".usvs-writing"


def _nearest_folder(path: Path) -> Path:
    for parent in path.parents:
        if parent.exists():
            return parent
    return Path(path.anchor)


def _try_write_in(folder: Path, where: str):
    if not folder.is_dir():
        raise ValueError(f"{where}: {folder} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ValueError(f"{where}: cannot write in {folder} ({exc.strerror or exc})") from None


def check_writable_file(path: Path, where: str):
    """Check that ``path`` can be created or replaced as a regular file (a trial file is created and
    removed in the nearest existing folder).

    Parameters
    ----------
    path : pathlib.Path
    where : str
        Begins the error line (the option and its value).

    Raises
    ------
    ValueError
        It exists and is not a regular file, is not writable, or its folder cannot be written in.
    """
    if path.exists() and not path.is_file():
        raise ValueError(f"{where}: exists and is not a regular file")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{where}: not writable")
    _try_write_in(path.parent if path.parent.exists() else _nearest_folder(path), where)


def check_writable_folder(path: Path, where: str):
    """Check that files can be written in the folder ``path`` (created later if absent).

    Parameters
    ----------
    path : pathlib.Path
    where : str
        Begins the error line (the option and its value).

    Raises
    ------
    ValueError
        It exists and is not a folder, or the nearest existing folder cannot be written in.
    """
    if path.exists() and not path.is_dir():
        raise ValueError(f"{where}: exists and is not a folder")
    _try_write_in(path if path.exists() else _nearest_folder(path), where)


def check_recording(path: Path) -> Path:
    """Check that a file begins as a Rerun recording.

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        No such file, or not a Rerun recording (.rrd).
    """
    if not Path(path).is_file():
        raise ValueError(f"recording {path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(len(RRD_MAGIC))
    if head != RRD_MAGIC:
        raise ValueError(f"recording {path}: not a Rerun recording (.rrd)")
    return Path(path)
