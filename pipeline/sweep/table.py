"""The results table of a sweep: one row per run, Parquet (pyarrow) or CSV by the file's suffix.

Rows are written as runs finish: each one is appended to a journal beside the table
(``results.parquet.journal.jsonl``, flushed and synced per row), and the table itself is rewritten
from all rows (to a temporary file renamed over it, so it is never half-written) every
:data:`SNAPSHOT_S` seconds and when the sweep ends or is interrupted; then the journal is removed.
A sweep killed outright leaves its journal, which the next sweep (or ``read_rows``) takes in: no
finished run is lost.  Opening an existing table resumes it: :attr:`ResultTable.done` holds the
ids of the runs it has.
"""
from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

from usvs.render.schema import number_or_text

__all__ = ["ResultTable", "read_rows", "SNAPSHOT_S", "FORMATS"]

SNAPSHOT_S = 10.0
FORMATS = (".parquet", ".csv")


def _format(path: Path) -> str:
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"{path}: the results table must end in .parquet or .csv")
    return path.suffix.lower()


def _journal(path: Path) -> Path:
    return path.with_name(path.name + ".journal.jsonl")


def read_rows(path: str | Path) -> list[dict]:
    """Every row of a results table (and of its journal, when a sweep left one), by run id."""
    path = Path(path)
    kind = _format(path)
    rows = {}
    if path.exists():
        for r in (_read_parquet(path) if kind == ".parquet" else _read_csv(path)):
            rows[r["run_id"]] = r
    journal = _journal(path)
    if journal.exists():
        with open(journal) as fh:
            for line in fh:
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:  # the last line of a sweep killed while writing it
                    continue
                rows[r["run_id"]] = r
    return list(rows.values())


def _read_parquet(path: Path) -> list[dict]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path).to_pylist()
    except (pa.ArrowInvalid, OSError) as exc:
        raise ValueError(f"{path}: not a readable Parquet file ({exc})") from None


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or "run_id" not in reader.fieldnames:
            raise ValueError(f"{path}: not a usvs sweep table (no run_id column)")
        return [{k: _parse_cell(v) for k, v in r.items()} for r in reader]


def _parse_cell(text: str):
    """A CSV cell back to its value: empty -> None, true/false, numbers, else the text."""
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    return number_or_text(text)


def _column_type(values: list):
    """The Arrow type of a column: bool, int64, float64 or string (None: null)."""
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.bool_()
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64()
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def _cast(v, kind):
    import pyarrow as pa

    if v is None:
        return None
    if kind == pa.float64():
        return float(v)
    if kind == pa.string() and not isinstance(v, str):
        return json.dumps(v) if not isinstance(v, float) or math.isfinite(v) else str(v)
    return v


class ResultTable:
    """The table at ``path`` (``.parquet`` or ``.csv``), opened to add rows (see the module)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.kind = _format(self.path)
        self.rows = read_rows(self.path)
        self.done = {r["run_id"] for r in self.rows}
        try:  # opened now: an unwritable place is an error before any run, not after the first
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._journal = open(_journal(self.path), "a")
        except OSError as exc:
            raise ValueError(f"{self.path}: cannot write the results table here ({exc.strerror})") from None
        self._last_snapshot = time.monotonic()

    def append(self, row: dict):
        """Add one run's row: to the journal now, to the table at the next snapshot."""
        self._journal.write(json.dumps(row, default=str) + "\n")
        self._journal.flush()
        os.fsync(self._journal.fileno())
        self.rows.append(row)
        self.done.add(row["run_id"])
        if time.monotonic() - self._last_snapshot > SNAPSHOT_S:
            self.snapshot()

    def snapshot(self):
        """Rewrite the table from all rows (atomically: a temporary file renamed over it)."""
        if not self.rows:
            return
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        if self.kind == ".parquet":
            self._write_parquet(tmp)
        else:
            self._write_csv(tmp)
        os.replace(tmp, self.path)
        self._last_snapshot = time.monotonic()

    def _columns(self) -> list[str]:
        cols = {}
        for r in self.rows:
            cols.update(dict.fromkeys(r))
        return list(cols)

    def _write_parquet(self, tmp: Path):
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {}
        for c in self._columns():
            values = [r.get(c) for r in self.rows]
            kind = _column_type(values)
            arrays[c] = pa.array([_cast(v, kind) for v in values], type=kind)
        pq.write_table(pa.table(arrays), tmp)

    def _write_csv(self, tmp: Path):
        cols = self._columns()
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in self.rows:
                w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})

    def close(self):
        """The last snapshot; then the journal is no longer needed and is removed."""
        self.snapshot()
        if self._journal is not None:
            self._journal.close()
            self._journal = None
        journal = _journal(self.path)
        if journal.exists() and (self.path.exists() or not self.rows):
            journal.unlink()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
