"""A run's bounded history for its plots: each step's numbers as it is made, at most a fixed number
of buckets however long the run.

:class:`DecimatedSeries` keeps rows of numbers (one per step) exactly while they fit in
``capacity`` buckets; then two neighbouring buckets are merged into one (a bucket then spans twice
as many steps), so the history holds between ``capacity / 2`` and ``capacity`` buckets.  Each
bucket keeps its first row, and per column its minimum and maximum with the steps they were at:
a time plot drawn through both (:meth:`DecimatedSeries.envelope`) loses no spike, a trajectory
drawn through the first rows (:meth:`DecimatedSeries.samples`) keeps the path's shape.  The first
and last rows are kept exactly.  :class:`ProbePlotHistory` and :class:`InstrumentPlotHistory` are
the loops' sinks (``log_probe_step``, ``log_instrument_step``) that fill them for
:mod:`usvs.pipeline.io.plots`.
"""
from __future__ import annotations

import numpy as np

from usvs.control import theta_u

__all__ = ["DecimatedSeries", "ProbePlotHistory", "InstrumentPlotHistory", "HISTORY_BUCKETS", "MAX_TARGETS",
           "probe_theta_u_rows"]

#: buckets a plotted series keeps at most: a run of up to this many steps is drawn exactly; about
#: 10 x the width of a plot in pixels (8 in at 110 dpi), 22 numbers a step: ~7 MB for a probe run
HISTORY_BUCKETS = 8192
#: distinct instrument targets drawn at most (a target that moves every step is drawn as its first ones)
MAX_TARGETS = 1000


class DecimatedSeries:
    """Rows of ``width`` numbers, one per step (its index ``k``), in at most ``capacity`` buckets.

    Parameters
    ----------
    width : int
        Numbers per row.
    capacity : int
        Buckets kept at most (even, >= 2).

    Raises
    ------
    ValueError
        ``capacity`` odd or below 2.
    """

    def __init__(self, width: int, capacity: int = HISTORY_BUCKETS):
        if capacity < 2 or capacity % 2:
            raise ValueError(f"capacity: an even number >= 2, got {capacity}")
        self.width, self.capacity = int(width), int(capacity)
        self.stride, self.buckets, self._fill, self.count = 1, 0, 0, 0
        shape = (self.capacity, self.width)
        self._k0 = np.zeros(self.capacity, dtype=np.int64)
        self._first, self._lo, self._hi = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        self._k_lo, self._k_hi = np.zeros(shape, dtype=np.int64), np.zeros(shape, dtype=np.int64)
        self._masks = np.zeros((2, self.capacity // 2, self.width), dtype=bool)  # for _halve
        self._spare = np.zeros((self.capacity // 2, self.width))  # for _halve
        self.last, self.k_last = None, None

    def add(self, k: int, row) -> None:
        """Add step ``k``'s row.

        Parameters
        ----------
        k : int
            The step index (increasing).
        row : array_like, shape (width,)
            Its numbers (NaN where not known).
        """
        row = np.asarray(row, dtype=np.float64).reshape(self.width)
        if self.buckets == 0 or self._fill == self.stride:
            if self.buckets == self.capacity:
                self._halve()
            b, self._fill = self.buckets, 0
            self.buckets += 1
            self._k0[b], self._first[b], self._lo[b], self._hi[b] = k, row, row, row
            self._k_lo[b], self._k_hi[b] = k, k
        else:
            b = self.buckets - 1
            lower = (row < self._lo[b]) | (np.isnan(self._lo[b]) & ~np.isnan(row))
            higher = (row > self._hi[b]) | (np.isnan(self._hi[b]) & ~np.isnan(row))
            self._lo[b, lower], self._k_lo[b, lower] = row[lower], k
            self._hi[b, higher], self._k_hi[b, higher] = row[higher], k
        self._fill += 1
        self.count += 1
        self.last, self.k_last = row, int(k)

    def _halve(self) -> None:
        """Merge each pair of neighbouring buckets: half as many, each twice as long (in place, in
        preallocated masks: no temporary the size of the history)."""
        a, b = slice(0, None, 2), slice(1, None, 2)
        take, tmp = self._masks
        for values, steps, better in ((self._lo, self._k_lo, np.less), (self._hi, self._k_hi, np.greater)):
            # the second bucket's extreme where it is beyond the first's, or where the first's is NaN
            np.isnan(values[a], out=take)
            np.isnan(values[b], out=tmp)
            np.logical_not(tmp, out=tmp)
            np.logical_and(take, tmp, out=take)
            better(values[b], values[a], out=tmp)
            np.logical_or(take, tmp, out=take)
            for dst, src, spare in ((values, values, self._spare), (steps, steps, self._spare.view(np.int64))):
                np.copyto(spare, src[b])  # the odd rows apart first: copyto between overlapping rows would copy
                np.copyto(dst[a], spare, where=take)
        half = self.capacity // 2
        for arr in (self._k0, self._first, self._lo, self._k_lo, self._hi, self._k_hi):
            for i in range(1, half):  # row i <- row 2 i, upwards: a row is read before it is written
                arr[i] = arr[2 * i]
        self.buckets, self.stride = half, self.stride * 2
        self._fill = self.stride  # the last merged bucket is full

    @property
    def exact(self) -> bool:
        """Every row is kept (no bucket spans two steps)."""
        return self.stride == 1

    @property
    def first(self) -> np.ndarray:
        """The first row."""
        return self._first[0]

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Every row while :attr:`exact`, else each bucket's first row and the last row (a trajectory's path).

        Returns
        -------
        steps : ndarray of int, shape (m,)
        rows : ndarray, shape (m, width)
        """
        k, rows = self._k0[: self.buckets], self._first[: self.buckets]
        if not self.exact and self.k_last != k[-1]:
            k, rows = np.append(k, self.k_last), np.vstack([rows, self.last])
        return k, rows

    def envelope(self, column: int) -> tuple[np.ndarray, np.ndarray]:
        """One column for a time plot: every row while :attr:`exact`, else each bucket's minimum and
        maximum in the order they came (no spike is lost).

        Parameters
        ----------
        column : int

        Returns
        -------
        steps : ndarray of int
        values : ndarray
        """
        if self.exact:
            return self._k0[: self.buckets], self._first[: self.buckets, column]
        n = self.buckets
        k_lo, k_hi = self._k_lo[:n, column], self._k_hi[:n, column]
        lo, hi = self._lo[:n, column], self._hi[:n, column]
        lo_first = k_lo <= k_hi
        k = np.column_stack([np.where(lo_first, k_lo, k_hi), np.where(lo_first, k_hi, k_lo)]).ravel()
        v = np.column_stack([np.where(lo_first, lo, hi), np.where(lo_first, hi, lo)]).ravel()
        return k, v


def probe_theta_u_rows(r, sc) -> tuple[np.ndarray, np.ndarray]:
    """theta-u of ``^{s*}R_s = ^0R_{s*}^T ^0R_s`` of one probe record (Krupa & Chaumette eq. 22, with
    the sign of :mod:`usvs.control.law`).

    Parameters
    ----------
    r : StepRecord
        A probe step (reads ``k``, ``wMs_hat`` and ``wMs``).
    sc : ProbeScenario
        Its scenario (``reference(k)``: the desired orientation ``^0R_{s*}``).

    Returns
    -------
    est, true : ndarray, shape (3,)
        The controller's estimate (its estimated pose, the assumed calibration) and the true one
        (NaN where the true pose is unknown), in deg.
    """
    ref = sc.reference(r.k).T
    est = np.degrees(theta_u(ref @ r.wMs_hat.rotation))
    true = np.degrees(theta_u(ref @ r.wMs.rotation)) if r.wMs is not None else np.full(3, np.nan)
    return est, true


class ProbePlotHistory:
    """A probe run's plotted numbers, step by step (a loop's sink, ``log_probe_step``).

    Parameters
    ----------
    sc : ProbeScenario
        The run's scenario (its desired orientation per step).
    n_points : int
        Tracked points n.
    capacity : int, optional
        Buckets kept at most (:class:`DecimatedSeries`).

    Attributes
    ----------
    series : DecimatedSeries
        Columns (:meth:`columns`): ``s_px`` (n, 2; px), theta-u estimated (3) and true (3) (deg),
        the estimated line directions ``u_s_hat`` in F_s (n, 3) and ``u0_hat`` in F_0 (n, 3).
    """

    def __init__(self, sc, n_points: int, capacity: int = HISTORY_BUCKETS):
        self.sc, self.n = sc, int(n_points)
        self.series = DecimatedSeries(2 * self.n + 6 + 6 * self.n, capacity)

    def log_probe_step(self, r) -> None:
        """Add one probe step record (:func:`probe_theta_u_rows` and its points and directions).

        Parameters
        ----------
        r : StepRecord
        """
        est, true = probe_theta_u_rows(r, self.sc)
        self.series.add(r.k, np.concatenate([np.ravel(r.s_px), est, true, np.ravel(r.u_s_hat), np.ravel(r.u0_hat)]))

    def columns(self, name: str) -> slice:
        """The columns of one quantity in :attr:`series`.

        Parameters
        ----------
        name : str
            ``s_px``, ``theta_u``, ``theta_u_true``, ``u_s`` or ``u0``.

        Returns
        -------
        slice
        """
        n = self.n
        start = {"s_px": 0, "theta_u": 2 * n, "theta_u_true": 2 * n + 3, "u_s": 2 * n + 6, "u0": 5 * n + 6}[name]
        return slice(start, start + {"s_px": 2 * n, "theta_u": 3, "theta_u_true": 3}.get(name, 3 * n))


class InstrumentPlotHistory:
    """An instrument run's plotted numbers, step by step (a loop's sink, ``log_instrument_step``).

    Parameters
    ----------
    capacity : int, optional
        Buckets kept at most (:class:`DecimatedSeries`).

    Attributes
    ----------
    series : DecimatedSeries
        Columns (:attr:`COLUMNS`): the crossings ``M`` and the true echoes (x, y of each, mm in
        F_P), the feature error (4; m, rad), delta (mm) and the fulcrum error (mm).
    targets : dict
        The distinct target points (mm, F_P), at most :data:`MAX_TARGETS`, in order of appearance.
    """

    #: the columns of :attr:`series`
    COLUMNS = {"M": slice(0, 4), "M_true": slice(4, 8), "error": slice(8, 12), "delta": 12, "fulcrum": 13}

    def __init__(self, capacity: int = HISTORY_BUCKETS):
        self.series = DecimatedSeries(14, capacity)
        self.targets = {}  # the distinct target points (mm, rounded to 1e-6), in order of appearance

    def log_instrument_step(self, r) -> None:
        """Add one instrument step record.

        Parameters
        ----------
        r : InstrumentStep
        """
        nan = np.full(4, np.nan)
        M = (r.M[:, :2] * 1e3).ravel() if r.M is not None else nan
        true = (r.M_true[:, :2] * 1e3).ravel() if r.M_true is not None else nan
        self.series.add(r.k, np.concatenate([M, true, r.error, [r.delta * 1e3, r.fulcrum_error_m * 1e3]]))
        t = r.target_s1
        for p in np.round(np.array([[t[0], t[2]], [t[1], t[3]]]) * 1e3, 6):
            if len(self.targets) < MAX_TARGETS:
                self.targets.setdefault(tuple(p), None)
