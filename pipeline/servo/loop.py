"""What both servo loops share: when to hold still, how long a point may coast, identity scoring.

A loop iteration is measure -> features -> law -> robot -> record (:mod:`usvs.pipeline.servo.probe`,
:mod:`usvs.pipeline.servo.instrument`); the rules here decide, from the tracker's states, whether
the measurement may be servoed on, and score a finished run's identities against the truth.
"""
from __future__ import annotations

import numpy as np

__all__ = ["COAST_FRAMES", "SERVO_STATES", "hold_reason", "count_id_switches", "ID_SWITCH_MARGIN_PX",
           "ID_UNDEFINED_BELOW_PX"]

#: consecutive frames a point may coast (prediction only) before the loop holds still
COAST_FRAMES = 3
#: track states that are a measurement of the point this frame
SERVO_STATES = ("confirmed", "fitted", "ideal")
#: a tracked point is counted as another's when nearer that one's truth by more than this (px)
ID_SWITCH_MARGIN_PX = 3.0
#: true points closer than this (px, about two blob radii) have no identity to switch
ID_UNDEFINED_BELOW_PX = 6.0


def hold_reason(states, coasting: list, max_coast: int = COAST_FRAMES, merged_ok: bool = False,
                name: str = "point") -> str | None:
    """Why a servo loop closed on these tracked points must hold still this frame, or None.

    Parameters
    ----------
    states : sequence of str
        The tracker's state of each point this frame.
    coasting : list of int
        Per-point count of consecutive coasting frames, updated in place.
    max_coast : int
        Frames a point may coast on its prediction before the loop holds still.
    merged_ok : bool
        A merged pair is still a measurement (the probe task joins its two points) or not (two
        jaws must be seen apart).
    name : str
        What a point is called in the reason ("point", "jaw").
    """
    for i, st in enumerate(states):
        coasting[i] = coasting[i] + 1 if st == "coasting" else 0
    for i, st in enumerate(states):
        if st in SERVO_STATES or (st == "merged" and merged_ok) or (st == "coasting" and coasting[i] <= max_coast):
            continue
        if st == "merged":
            return "the two blobs merged in the image: only one point is measured, holding still"
        why = f" for {coasting[i]} frames" if st == "coasting" else ""
        return f"{name} {i + 1} is {st}{why}: tracking lost, holding still"
    return None


def count_id_switches(steps) -> int:
    """Identity switch events over a run: a measured point nearer another point's truth than its
    own (by more than ``ID_SWITCH_MARGIN_PX``), counted when its owner changes.

    ``steps``: ``(measured_px, true_px, states)`` per iteration, each ``(n, 2)`` pixels (NaN where
    not measured or not seen) and ``n`` state strings (may be empty).  Merged points share one blob
    and frames whose true points are within ``ID_UNDEFINED_BELOW_PX`` have no identity to switch.
    """
    switches, owner = 0, {}
    for s_px, true_px, states in steps:
        if s_px is None or true_px is None or not np.all(np.isfinite(true_px)):
            continue
        n = len(true_px)
        if n > 1 and min(np.hypot(*(true_px[a] - true_px[b])) for a in range(n) for b in range(a)) < ID_UNDEFINED_BELOW_PX:
            continue
        for i in range(len(s_px)):
            if (states and states[i] == "merged") or not np.all(np.isfinite(s_px[i])):
                continue
            d = np.hypot(*(true_px - s_px[i]).T)
            now = int(np.argmin(d)) if d.min() + ID_SWITCH_MARGIN_PX < d[i] else i
            if now != owner.get(i, i):
                switches += 1
            owner[i] = now
    return switches
