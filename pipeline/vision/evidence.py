"""Evidence over frames that a track follows its echo, not speckle: the tracker's ``confirmed``.

One frame's evidence is the log-likelihood ratio of the blob a point takes being its echo versus a
clutter maximum (a speckle grain) at least as bright::

    z = ln( P_D N(nu; 0, S) / lambda )

with ``nu`` the innovation (px), ``S`` its covariance (px^2, prediction plus measurement),
``P_D`` the echo's detection probability and ``lambda`` the density (per px^2) of the other
maxima around the blob at least as bright as it (:attr:`Detection.clutter_density`: counted, and
above the median maximum from the fitted tail of their brightness), less a Gaussian penalty on
the blob's contrast departing from the echo's while confirmed (``appearance_db``): the speckle
grain a track drifts onto is rarely as bright as its echo (on the 5 dB condition it is
brighter); ``z`` clipped to [``MIN_FRAME_LLR``, ``MAX_FRAME_LLR``] with the penalty in it.  In a
noise-free background (a wire in water) nothing around is as bright: ``lambda = 0``, ``z`` the
maximum whatever the contrast (no clutter to tell the blob from).  A frame without a blob observes nothing: the mean
is kept, its weight forgotten (the state says ``coasting``).  The
evidence is the exponentially weighted mean of ``z`` over the frames the track has had (memory
``memory`` per frame: speckle moves with the tissue, so frames are not independent looks and a
mean, not a sum, is the statistic), and
the point is confirmed by hysteresis: once the mean reaches ``confirm_llr``, while it stays above
``keep_llr``.  An echo tracked in speckle it outshines has ``z`` of 5 to 7 every frame; a track that
holds a speckle grain as bright as the rest of its gate has 1 to 3, with jumps to negative values
when it changes grain (measured on ``usvs bench track``'s 5 and 10 dB conditions); a seeded
point starts at ``confirm_llr`` (the user's click vouches for the echo).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EvidenceConfig", "EchoEvidence", "association_llr"]

#: one frame's ratio is taken within these bounds (nepers): no clutter at all as bright, or a
#: singular innovation covariance, is one frame's strong evidence, not a certainty
MIN_FRAME_LLR = -20.0
MAX_FRAME_LLR = 8.0
#: the echo's contrast is a running mean: this of the last mean plus the rest of the new blob's
REF_KEEP = 0.8
#: an echo that stood without clutter as bright around it in more than this fraction of its
#: confirmed frames (running mean) caps no brighter blob at its ratio: it had no rival either
ALONE_FRACTION = 0.5


@dataclass(frozen=True)
class EvidenceConfig:
    """Settings of the confirmed state's evidence (log-likelihood ratios in nepers per frame).

    Attributes
    ----------
    detection_prob : float
        Probability that the echo is detected in a frame (``P_D``).
    appearance_db : float
        Spread (dB) of an echo's blob contrast about the contrast it had while confirmed.
    memory : float
        Weight of the last mean in the running mean of the per-frame ratio (0 to 1; 0.7: about
        three frames).
    confirm_llr, keep_llr : float
        The mean a point needs to become confirmed, and to stay confirmed.
    """

    detection_prob: float = 0.9
    memory: float = 0.7
    appearance_db: float = 2.0
    confirm_llr: float = 5.0
    keep_llr: float = 2.5

    def __post_init__(self):
        if not 0.0 < self.detection_prob < 1.0:
            raise ValueError(f"evidence detection_prob: must be in (0, 1), got {self.detection_prob}")
        if not 0.0 <= self.memory < 1.0:
            raise ValueError(f"evidence memory: must be in [0, 1), got {self.memory}")
        if not self.keep_llr <= self.confirm_llr:
            raise ValueError(f"evidence keep_llr ({self.keep_llr}) must not exceed confirm_llr ({self.confirm_llr})")


def association_llr(nu, s, clutter_density: float, detection_prob: float, clip: bool = True) -> float:
    """One frame's ``z = ln(P_D N(nu; 0, S) / lambda)`` (nepers; ``clip=False``: not clipped
    to [``MIN_FRAME_LLR``, ``MAX_FRAME_LLR``], +inf without clutter).

    Parameters
    ----------
    nu : array_like (2,)
        Innovation: the blob minus the predicted position (px).
    s : array_like (2, 2)
        Innovation covariance (px^2).
    clutter_density : float
        Maxima at least as bright as the blob per px^2 (0: none: ``MAX_FRAME_LLR``).
    detection_prob : float
        ``P_D``.
    """
    nu = np.asarray(nu, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    det_s = float(s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0])
    if not det_s > 0:
        return MIN_FRAME_LLR
    m2 = float((s[1, 1] * nu[0] ** 2 - (s[0, 1] + s[1, 0]) * nu[0] * nu[1] + s[0, 0] * nu[1] ** 2) / det_s)
    lam = float(clutter_density)
    if not lam > 0:
        return MAX_FRAME_LLR if clip else float("inf")
    z = np.log(detection_prob) - 0.5 * m2 - np.log(2.0 * np.pi * np.sqrt(det_s)) - np.log(lam)
    return float(np.clip(z, MIN_FRAME_LLR, MAX_FRAME_LLR)) if clip else float(z)


class EchoEvidence:
    """The running evidence of one track (see the module docstring).

    Parameters
    ----------
    config : EvidenceConfig
    vouched : bool
        The track starts on its echo (a seed clicked on this frame): its mean starts at
        ``confirm_llr`` with one frame's weight, confirmed.
    seeded : bool
        The track is a seed's point: it claims the echo clicked, not just an echo, so once not
        confirmed it is confirmed again only with a reference of that echo's blobs (``ref_db``, from
        its confirmed frames): a track that never had one (its first blob far from the click, or
        started after the click's frame on a blob near a stale click) names no echo, and a speckle
        grain as bright as an echo earns the ratio as well as one (measured on ``usvs bench
        track``'s 5 dB condition over speckle seeds).
    """

    def __init__(self, config: EvidenceConfig = EvidenceConfig(), vouched: bool = False, seeded: bool = False):
        self.cfg = config
        self.seeded = seeded or vouched
        # the weighted sums of the mean: a vouched track starts with one frame's weight at
        # confirm_llr (the click is one look, not a history: the frames after it must bear it out),
        # a new one with none (its mean is that of the frames it has had)
        self._w = 1.0 if vouched else 0.0
        self._wz = self._w * config.confirm_llr
        self.confirmed = vouched
        self.ref_db: float | None = None  # the contrast of the blobs taken while confirmed (dB, running mean)
        self.ref_llr: float | None = None  # their association ratio (nepers, running mean)
        self.ref_alone = 0.0  # the fraction of them without clutter as bright around (running mean)

    @property
    def mean(self) -> float:
        """The weighted mean log-likelihood ratio (nepers per frame; NaN before the first frame)."""
        return self._wz / self._w if self._w > 0 else float("nan")

    def _add(self, z: float) -> None:
        c = self.cfg
        self._w = c.memory * self._w + 1.0
        self._wz = c.memory * self._wz + z
        m = self.mean
        may_confirm = not self.seeded or self.ref_db is not None
        self.confirmed = (m >= c.confirm_llr and may_confirm) or (self.confirmed and m >= c.keep_llr)

    def taken(self, nu, s, clutter_density: float, contrast_db: float) -> None:
        """A frame where the track took a blob of ``contrast_db`` at innovation ``nu`` (px),
        covariance ``s`` (px^2): the association's ratio with the blob's contrast's likelihood
        (:meth:`appearance_llr`) in it, clipped to ``MAX_FRAME_LLR`` together.  A blob brighter
        than the echo was while confirmed has a ratio no higher than the echo's own (``ref_llr``,
        their running mean): it is rarer clutter than the echo, but no likelier the echo for it (a
        track that lost a faint echo and took a bright speckle grain would otherwise confirm on the
        grain: measured on ``usvs bench track``'s 5 and 10 dB conditions over speckle seeds).
        Without clutter as bright (a noise-free background: a wire in water) the ratio is
        unbounded: the blob has no rival to be told from, whatever its contrast (a real echo fades
        and brightens by 10-20 dB over a freehand sweep), and an echo that mostly had no rival
        either (``ref_alone`` >= ``ALONE_FRACTION``) caps nothing."""
        z = max(association_llr(nu, s, clutter_density, self.cfg.detection_prob, clip=False), MIN_FRAME_LLR)
        alone = not np.isfinite(z)
        if self.ref_llr is not None and contrast_db > self.ref_db and self.ref_alone < ALONE_FRACTION:
            z = min(z, self.ref_llr)  # brighter than a rivalled echo: no likelier it
        self._add(min(z + self.appearance_llr(contrast_db), MAX_FRAME_LLR))
        if self.confirmed:
            z = min(z, MAX_FRAME_LLR)
            first = self.ref_db is None
            self.ref_db = contrast_db if first else REF_KEEP * self.ref_db + (1.0 - REF_KEEP) * contrast_db
            self.ref_llr = z if first else REF_KEEP * self.ref_llr + (1.0 - REF_KEEP) * z
            self.ref_alone = float(alone) if first else REF_KEEP * self.ref_alone + (1.0 - REF_KEEP) * alone

    def appearance_llr(self, contrast_db: float) -> float:
        """``-(c - c_echo)^2 / (2 appearance_db^2)`` (nepers): a blob brighter or fainter than the
        echo was while confirmed (``c_echo``, a running mean) is less likely the echo (0 before the
        echo's contrast is known)."""
        if self.ref_db is None:
            return 0.0
        return -0.5 * ((contrast_db - self.ref_db) / self.cfg.appearance_db) ** 2

    def unseen(self) -> None:
        """A frame without a blob for the track (coasting, merged): nothing observed, the mean is
        kept and its weight forgotten by ``memory`` (the next blob taken counts the more)."""
        self._w *= self.cfg.memory
        self._wz *= self.cfg.memory
