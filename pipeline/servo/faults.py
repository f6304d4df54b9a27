"""Fault injection: the ``[faults]`` table of a scenario and ``usvs servo --faults SPEC``.

Faults act where a real set-up has them: on the image stream (a frame dropped, alone or in bursts;
a frozen frame, its pixels sent again; a latency spike), on the image (an acoustic shadow over a
feature point, a spurious bright blob beside one), on the tracker's output (two points swapped, one
point jumping) and on the robot link (a command lost: the robot goes on with the last one it got
until its own command timeout).  Frames are counted from 0 at the first image; every random draw
is seeded.  ``--faults`` takes the table's fields as ``name=value`` pairs separated by commas.
"""
from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from usvs.render.schema import number_or_text, validate

__all__ = ["FaultsTable", "FaultInjector", "parse_faults", "NO_FAULTS"]

#: the shadow's radius (px) and the fraction of the echo it lets through
SHADOW_RADIUS_PX = 25.0
SHADOW_GAIN = 0.08
#: a spurious blob's radius (px, Gaussian sigma) and its grey level over the image there
BLOB_SIGMA_PX = 3.0
BLOB_GREY = 230.0


class FaultsTable(BaseModel):
    """``[faults]``: which faults, when (frame index) and how strong.  Every field is optional."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    seed: int = Field(0, ge=0, description="seed of the random faults")
    drop_probability: float = Field(0.0, ge=0, le=1, description="a frame is lost with this probability")
    drop_burst: int = Field(1, ge=1, le=10000, description="frames lost in a row when one is")
    frozen_at: int | None = Field(None, ge=1, description="from this frame the scanner sends the last image again")
    frozen_frames: int = Field(5, ge=1, le=10000)
    spike_at: int | None = Field(None, ge=0, description="this frame arrives late by spike_s more")
    spike_s: float = Field(0.5, gt=0, le=60)
    shadow_at: int | None = Field(None, ge=0, description="an acoustic shadow over a point from this frame")
    shadow_frames: int = Field(10, ge=1, le=10000)
    shadow_point: int = Field(1, ge=1, le=2, description="which point (1 or 2)")
    blob_at: int | None = Field(None, ge=0, description="a spurious bright blob near a point from this frame")
    blob_frames: int = Field(10, ge=1, le=10000)
    blob_point: int = Field(1, ge=1, le=2)
    blob_distance_px: float = Field(15.0, gt=0, le=1000)
    swap_at: int | None = Field(None, ge=0, description="the tracker's two points swapped from this frame")
    swap_frames: int = Field(5, ge=1, le=10000)
    jump_at: int | None = Field(None, ge=0, description="one tracked point jumps from this frame")
    jump_frames: int = Field(5, ge=1, le=10000)
    jump_point: int = Field(1, ge=1, le=2)
    jump_px: float = Field(30.0, gt=0, le=10000)
    command_loss_probability: float = Field(0.0, ge=0, le=1, description="a robot command is lost")

    @property
    def any(self) -> bool:
        """Whether any fault is set."""
        return self != NO_FAULTS


NO_FAULTS = FaultsTable()


def parse_faults(spec: str | None, base: FaultsTable | None = None) -> FaultsTable:
    """``--faults SPEC``: ``name=value`` pairs (the ``[faults]`` fields) separated by commas, over
    ``base`` (the scenario's table); ValueError naming the field."""
    fields = dict(base.model_dump(exclude_defaults=True)) if base is not None else {}
    for item in (spec or "").split(","):
        if not item.strip():
            continue
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--faults: expected name=value, got {item.strip()!r}")
        fields[name.strip()] = number_or_text(value.strip())
    return validate(FaultsTable, fields, "--faults")


def _within(k: int, at: int | None, n: int) -> bool:
    return at is not None and at <= k < at + n


class FaultInjector:
    """The faults of one run, frame by frame (``table``), with their own seeded generator."""

    def __init__(self, table: FaultsTable):
        self.t = table
        self.rng = np.random.default_rng(table.seed)
        self._drop_left = 0
        self.counts = {"dropped": 0, "frozen": 0, "spiked": 0, "shadowed": 0, "blobs": 0, "swapped": 0,
                       "jumped": 0, "commands_lost": 0}

    def dropped(self, k: int) -> bool:
        """Frame ``k`` never reaches the loop."""
        if self._drop_left == 0 and self.t.drop_probability > 0 and self.rng.random() < self.t.drop_probability:
            self._drop_left = self.t.drop_burst
        if self._drop_left > 0:
            self._drop_left -= 1
            self.counts["dropped"] += 1
            return True
        return False

    def frozen(self, k: int) -> bool:
        """Frame ``k``'s image is the last one sent again (a frozen scanner)."""
        hit = _within(k, self.t.frozen_at, self.t.frozen_frames)
        self.counts["frozen"] += hit
        return hit

    def extra_latency_s(self, k: int) -> float:
        """Frame ``k``'s latency spike (s)."""
        if self.t.spike_at == k:
            self.counts["spiked"] += 1
            return self.t.spike_s
        return 0.0

    def image(self, k: int, image: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
        """Frame ``k``'s image with its shadow and spurious blob (``truth_px``: the true points (n, 2) px)."""
        t = self.t
        shadow, blob = _within(k, t.shadow_at, t.shadow_frames), _within(k, t.blob_at, t.blob_frames)
        if not (shadow or blob) or truth_px is None:
            return image
        out = image.astype(np.float32)
        rows, cols = np.mgrid[0:image.shape[0], 0:image.shape[1]]
        if shadow and np.all(np.isfinite(truth_px[t.shadow_point - 1])):
            x, y = truth_px[t.shadow_point - 1]
            # the shadow falls below the point too (the beam is blocked from there on)
            inside = (np.abs(cols - x) < SHADOW_RADIUS_PX) & (rows > y - SHADOW_RADIUS_PX)
            out[inside] *= SHADOW_GAIN
            self.counts["shadowed"] += 1
        if blob and np.all(np.isfinite(truth_px[t.blob_point - 1])):
            x, y = truth_px[t.blob_point - 1] + np.array([t.blob_distance_px, 0.0])
            g = np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * BLOB_SIGMA_PX**2))
            out = np.maximum(out, BLOB_GREY * g)
            self.counts["blobs"] += 1
        return np.clip(out, 0, 255).astype(image.dtype)

    def points(self, k: int, s_px, points_m, pixel_m: float = 1e-4):
        """The tracker's output of frame ``k`` swapped or with a point jumped along the image's x
        axis (``pixel_m``: the pixel width, m, to move ``points_m`` with ``s_px``): ``(s_px, points_m)``."""
        t = self.t
        if _within(k, t.swap_at, t.swap_frames):
            self.counts["swapped"] += 1
            return (None if s_px is None else s_px[::-1].copy()), (None if points_m is None else points_m[::-1].copy())
        if _within(k, t.jump_at, t.jump_frames):
            self.counts["jumped"] += 1
            i = t.jump_point - 1
            if s_px is not None:
                s_px = s_px.copy()
                s_px[i, 0] += t.jump_px
            if points_m is not None:
                points_m = points_m.copy()
                points_m[i, 0] += t.jump_px * pixel_m
        return s_px, points_m

    def command_lost(self) -> bool:
        """This command period's command does not reach the robot."""
        hit = self.t.command_loss_probability > 0 and self.rng.random() < self.t.command_loss_probability
        self.counts["commands_lost"] += hit
        return bool(hit)
