"""The machine a benchmark runs on: CPU time the host took for other guests, resident memory."""
from __future__ import annotations

import resource

__all__ = ["CpuSteal", "rss_mb"]

#: ``/proc/stat`` cpu line: user nice system idle iowait irq softirq steal ...; steal is column 8
_STEAL_COLUMN = 7
_MACHINE_COLUMNS = 8  # the columns that add up to the machine time (guest time is inside user)


class CpuSteal:
    """Context manager: the share of this (virtual) machine's CPU time taken by the hypervisor for
    other guests while the block ran (the ``steal`` column of ``/proc/stat``), ``fraction`` in
    [0, 1], or None where the kernel does not report it.  Frames per second on a shared host move
    with it: a benchmark quotes it beside its figures."""

    @staticmethod
    def _times():
        try:
            with open("/proc/stat") as fh:
                vals = [int(v) for v in fh.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        if len(vals) < _MACHINE_COLUMNS:
            return None
        return vals[_STEAL_COLUMN], sum(vals[:_MACHINE_COLUMNS])

    def __enter__(self):
        self._t0 = self._times()
        self.fraction = None
        return self

    def __exit__(self, *exc):
        t1 = self._times()
        if self._t0 is not None and t1 is not None and t1[1] > self._t0[1]:
            self.fraction = (t1[0] - self._t0[0]) / (t1[1] - self._t0[1])
        return False


def rss_mb() -> float:
    """Resident memory of this process (MB, 2**20 bytes), from ``/proc/self/statm``."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 2**20
