"""How far a model's confidence can be trusted, and temperature scaling to fix it.

Pure numpy on (confidence, correct) pairs; the measuring loop is :mod:`fapc.eval.evaluate`.

- **Confidence** is the softmax probability of the predicted label (the segmenter's
  ``confidence``, after the model's temperature), in [1/C, 1].
- **Reliability bins**: ``BINS`` = 15 equal-width bins of confidence, [k/15, (k+1)/15),
  the last one closed at 1. Per bin: points, their mean confidence, their accuracy.
- **Expected calibration error** (Guo et al. 2017): ECE = sum_b (n_b / N) |acc_b - conf_b|
  over the bins, = sum_b |correct_b - confidence sum_b| / N.
- **Confident mistakes**: the share of the wrong points whose confidence is >= 0.9.
- **Temperature scaling** (Guo et al. 2017): one T > 0, logits / T, fitted by minimising
  the negative log-likelihood of the true classes; the argmax, so every label, is the
  same for any T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BINS = 15  # equal-width reliability bins
HIGH = 0.9  # a mistake with at least this confidence is a confident one
HIST_BINS = 500  # confidence histogram of ConfidenceHistogram: medians to 0.002


def _bin_of(confidence: np.ndarray, bins: int) -> np.ndarray:
    conf = np.clip(np.asarray(confidence, np.float64), 0.0, 1.0)
    return np.minimum((conf * bins).astype(np.int64), bins - 1)


@dataclass(frozen=True)
class Reliability:
    """Points pooled into equal-width confidence bins; scans add up with ``+``.

    Attributes:
        count: (B,) int64 points per bin.
        confidence: (B,) float64 sum of their confidences.
        correct: (B,) int64 of them labelled right.
        wrong_high: wrong points with confidence >= :data:`HIGH`.
    """

    count: np.ndarray
    confidence: np.ndarray
    correct: np.ndarray
    wrong_high: int = 0

    @classmethod
    def empty(cls, bins: int = BINS) -> Reliability:
        return cls(np.zeros(bins, np.int64), np.zeros(bins), np.zeros(bins, np.int64), 0)

    def __add__(self, other: Reliability) -> Reliability:
        return Reliability(self.count + other.count, self.confidence + other.confidence,
                           self.correct + other.correct, self.wrong_high + other.wrong_high)

    @property
    def points(self) -> int:
        return int(self.count.sum())

    @property
    def accuracy(self) -> float:
        """Share of the points labelled right (NaN without points)."""
        return float(self.correct.sum() / self.points) if self.points else math.nan

    @property
    def mean_confidence(self) -> float:
        return float(self.confidence.sum() / self.points) if self.points else math.nan

    @property
    def ece(self) -> float:
        """Expected calibration error over the bins (NaN without points)."""
        if not self.points:
            return math.nan
        return float(np.abs(self.correct - self.confidence).sum() / self.points)

    @property
    def wrong_high_share(self) -> float:
        """Share of the wrong points with confidence >= :data:`HIGH` (NaN: none wrong)."""
        wrong = self.points - int(self.correct.sum())
        return self.wrong_high / wrong if wrong else math.nan

    @property
    def bin_accuracy(self) -> np.ndarray:
        """(B,) float64 accuracy per bin, NaN where empty."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, self.correct / np.maximum(self.count, 1), np.nan)

    @property
    def bin_confidence(self) -> np.ndarray:
        """(B,) float64 mean confidence per bin, NaN where empty."""
        return np.where(self.count > 0, self.confidence / np.maximum(self.count, 1), np.nan)


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = BINS) -> Reliability:
    """Bin points by confidence.

    Args:
        confidence: (N,) float confidences in [0, 1] (clipped).
        correct: (N,) bool, whether each point's label is right.
    """
    confidence = np.asarray(confidence, np.float64).reshape(-1)
    correct = np.asarray(correct, bool).reshape(-1)
    if confidence.shape != correct.shape:
        raise ValueError(f"confidence {confidence.shape} and correct {correct.shape} differ")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    b = _bin_of(confidence, bins)
    return Reliability(
        np.bincount(b, minlength=bins).astype(np.int64),
        np.bincount(b, weights=confidence, minlength=bins),
        np.bincount(b, weights=correct, minlength=bins).astype(np.int64),
        int(((confidence >= HIGH) & ~correct).sum()),
    )


@dataclass(frozen=True)
class ConfidenceHistogram:
    """Confidences of points by NYU40 id, as a fine histogram (medians pool over scans).

    Attributes:
        ids: (I,) int64 the NYU40 ids counted.
        counts: (I, HIST_BINS) int64 points per id and confidence bin.
    """

    ids: np.ndarray
    counts: np.ndarray

    @classmethod
    def empty(cls, ids) -> ConfidenceHistogram:
        ids = np.asarray(ids, np.int64)
        return cls(ids, np.zeros((len(ids), HIST_BINS), np.int64))

    def __add__(self, other: ConfidenceHistogram) -> ConfidenceHistogram:
        if not np.array_equal(self.ids, other.ids):
            raise ValueError("histograms of different ids")
        return ConfidenceHistogram(self.ids, self.counts + other.counts)

    def add(self, nyu40: np.ndarray, confidence: np.ndarray) -> ConfidenceHistogram:
        """A copy with (N,) points of NYU40 ids ``nyu40`` and ``confidence`` added (ids
        not counted are left out)."""
        nyu40 = np.asarray(nyu40, np.int64).reshape(-1)
        row = np.searchsorted(self.ids, nyu40)
        row = np.minimum(row, max(len(self.ids) - 1, 0))
        keep = (self.ids[row] == nyu40) if len(self.ids) else np.zeros(len(nyu40), bool)
        flat = row[keep] * HIST_BINS + _bin_of(np.asarray(confidence)[keep], HIST_BINS)
        counts = np.bincount(flat, minlength=self.counts.size).reshape(self.counts.shape)
        return ConfidenceHistogram(self.ids, self.counts + counts)

    def points(self, ids=None) -> int:
        return int(self._rows(ids).sum())

    def median(self, ids=None) -> float:
        """Median confidence of the points of ``ids`` (None: all), to 1/HIST_BINS
        (linear within the bin); NaN without points."""
        hist = self._rows(ids)
        n = hist.sum()
        if n == 0:
            return math.nan
        cum = np.cumsum(hist)
        k = int(np.searchsorted(cum, n / 2))  # the bin holding the middle point
        below = cum[k] - hist[k]
        return float((k + (n / 2 - below) / hist[k]) / HIST_BINS)

    def _rows(self, ids) -> np.ndarray:
        if ids is None:
            return self.counts.sum(axis=0)
        return self.counts[np.isin(self.ids, np.asarray(ids))].sum(axis=0)


# --- temperature scaling -----------------------------------------------------------------


def nll(logits: np.ndarray, targets: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood of ``targets`` under softmax(logits / T).

    Args:
        logits: (N, C) float; targets: (N,) int class indices.
    """
    z = np.asarray(logits, np.float64) / float(temperature)
    z = z - z.max(axis=1, keepdims=True)
    lse = np.log(np.exp(z).sum(axis=1))
    return float(np.mean(lse - z[np.arange(len(z)), np.asarray(targets, np.int64)]))


def fit_temperature(logits: np.ndarray, targets: np.ndarray,
                    bounds: tuple[float, float] = (0.05, 20.0)) -> float:
    """The temperature T that minimises :func:`nll` (bounded search over log T).

    The NLL is convex in 1/T, so the bounded scalar search finds the one minimum.

    Args:
        logits: (N, C) float; targets: (N,) int class indices, N >= 1.
    """
    from scipy.optimize import minimize_scalar

    logits = np.asarray(logits, np.float64)
    targets = np.asarray(targets, np.int64)
    if logits.ndim != 2 or len(logits) != len(targets) or not len(targets):
        raise ValueError(f"need (N, C) logits and (N,) targets, N >= 1; got {logits.shape}, "
                         f"{targets.shape}")
    if targets.min() < 0 or targets.max() >= logits.shape[1]:
        raise ValueError("targets must be class indices of the logits")
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    res = minimize_scalar(lambda t: nll(logits, targets, math.exp(t)), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-5})
    return float(math.exp(res.x))


__all__ = [
    "BINS",
    "HIGH",
    "ConfidenceHistogram",
    "Reliability",
    "fit_temperature",
    "nll",
    "reliability",
]
